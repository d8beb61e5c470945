"""The compiled kernels: declared signatures only, compiled under a machine-wide lock.

A kernel that numba may specialise at a call (an omitted optional argument, another dtype) lets
two processes compiling different specialisations at once corrupt its on-disk cache, which then
kills every worker that loads it with a segmentation fault (a fresh clone's first suite run did).
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

import ocp.geodesic.kernels as geodesic_kernels
import ocp.static.kernels as static_kernels
from tests.conftest import start_bound

ROOT = Path(__file__).resolve().parents[1]


def _kernels():
    for module in (static_kernels, geodesic_kernels):
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.__module__ == module.__name__:
                yield f"{module.__name__}.{name}", value
            if hasattr(value, "dispatchers"):  # a threaded kernel's two builds (the threaded one compiled now)
                for i, dispatcher in enumerate(value.dispatchers()):
                    yield f"{module.__name__}.{name}[{i}]", dispatcher


def test_every_kernel_has_its_signatures_and_compiles_no_other():
    kernels = dict(_kernels())
    assert "ocp.static.kernels.legendre" in kernels and "ocp.geodesic.kernels.relax[0]" in kernels
    for name, dispatcher in kernels.items():
        if dispatcher.targetoptions.get("inline") == "always":  # inlined into its callers, never called
            continue
        assert dispatcher.signatures, name
        assert not dispatcher._can_compile, f"{name} would compile a new specialisation at a call"


def test_a_call_of_another_type_is_refused_not_compiled():
    shape, axes, offsets = np.array([4, 4], np.int64), np.linspace(0, 1, 8), np.array([0, 4, 8], np.int64)
    u = np.random.default_rng(0).random(16)
    before = len(static_kernels.legendre.signatures)
    assert static_kernels.legendre(u, shape, axes, offsets, 1).shape == (16,)
    with pytest.raises(TypeError):
        static_kernels.legendre(u, shape, axes, offsets)  # the thread count omitted
    with pytest.raises(TypeError):
        static_kernels.legendre(u.astype(np.float32), shape, axes, offsets, 1)
    assert len(static_kernels.legendre.signatures) == before


def _waiting_for_flock(pid: int) -> bool:
    """/proc/locks lists a process blocked on a lock with "->" before its entry."""
    return any(
        line.split()[1] == "->" and line.split()[5] == str(pid) for line in Path("/proc/locks").read_text().splitlines()
    )


@pytest.mark.skipif(not Path("/proc/locks").exists(), reason="reads Linux's /proc/locks")
def test_a_second_process_waits_for_the_one_compiling(tmp_path):
    """While one process holds the lock (compiling), another's kernel declaration waits for it,
    then compiles (or loads) and runs."""
    module = tmp_path / "one_kernel.py"
    module.write_text(
        textwrap.dedent(
            """
            from ocp.core.compiled import kernel

            @kernel(["int64(int64)"])
            def successor(n):
                return n + 1

            print(successor(41))
            """
        )
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": f"{ROOT}:{tmp_path}"}
    (tmp_path / "cache").mkdir()  # where the child's lock will be: its NUMBA_CACHE_DIR
    lock = tmp_path / "cache" / f"densitrack-numba-{os.getuid()}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        child = subprocess.Popen(
            [sys.executable, "-c", "import one_kernel"], env=env, stdout=subprocess.PIPE, text=True
        )
        t0 = time.monotonic()
        while not _waiting_for_flock(child.pid) and child.poll() is None and time.monotonic() - t0 < start_bound():
            time.sleep(0.01)
        assert child.poll() is None and _waiting_for_flock(child.pid)
    finally:
        os.close(fd)  # releases the lock
    out, _ = child.communicate(timeout=start_bound())
    assert child.returncode == 0 and out.strip() == "42"


def test_the_images_warm_up_line_compiles_the_threaded_builds():
    """The Dockerfile's warm-up command, as written, runs (here: compiles or loads the threaded
    builds the suite's one-thread solves never call)."""
    line = next(line for line in (ROOT / "Dockerfile").read_text().splitlines() if "warm_up" in line)
    command = line.split('python -c "', 1)[1].rsplit('"', 1)[0]
    assert "threaded=True" in command
    exec(command, {})
    for dispatcher in geodesic_kernels.relax.dispatchers():
        assert dispatcher.signatures


def test_a_threaded_build_has_cache_entries_of_its_own():
    """numba's cache keys a build by name and signature, not by its flags: a threaded build under
    the sequential one's name loaded the sequential machine code (at 48³ × 32 the prox took 37 ms
    on two threads as on one; 20 ms with entries of its own)."""
    names = set()
    for name, value in vars(geodesic_kernels).items():
        if hasattr(value, "dispatchers"):
            threaded, sequential = value.dispatchers()
            assert threaded.targetoptions.get("parallel") and not sequential.targetoptions.get("parallel"), name
            pair = {d._cache._cache_file._index_name for d in (threaded, sequential)}
            assert len(pair) == 2, name
            names |= pair
    assert len(names) >= 20
