"""A throwaway PostgreSQL server for the tests: a cluster in a temporary directory, trust
authentication on a loopback port, removed when it is done with.

``python -m tests.postgres start`` prints its URL and directory (``export
DENSITRACK_TEST_POSTGRES_URL=<url>`` points the tests at it); ``python -m tests.postgres stop
DIR`` stops and removes it. Without that variable the test suite starts one itself when
Debian's ``postgresql`` package is installed (``.ci/run`` installs it).
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

DATABASE = "densitrack"


def binaries() -> Path | None:
    """The server's programs (Debian keeps them under /usr/lib/postgresql/<version>/bin)."""
    found = shutil.which("initdb")
    if found:  # the real directory: a link on PATH may stand for initdb alone
        return Path(found).resolve().parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    return Path(versions[-1]).parent if versions else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """A cluster of its own: :meth:`start` (again after :meth:`stop`: the same data), :meth:`remove`."""

    def __init__(self, port: int | None = None) -> None:
        bin_dir = binaries()
        if bin_dir is None:
            raise FileNotFoundError("no PostgreSQL server programs (initdb): install Debian's postgresql package")
        self.bin, self.port = bin_dir, port or free_port()
        self.root = Path(tempfile.mkdtemp(prefix="densitrack-pg-"))
        if os.geteuid() == 0:  # initdb and postgres refuse to run as root: they run as postgres
            user = pwd.getpwnam("postgres")
            os.chown(self.root, user.pw_uid, user.pw_gid)
        self.data = self.root / "data"
        self.url = f"postgresql://postgres@127.0.0.1:{self.port}/{DATABASE}"
        self._created = False

    def _run(self, program: str, *args: str) -> None:
        command = [str(self.bin / program), *args]
        if os.geteuid() == 0:
            command = ["runuser", "-u", "postgres", "--", *command]
        done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{program} failed: {done.stderr.decode(errors='replace').strip()}")

    def start(self) -> Cluster:
        if not self.data.exists():
            self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8")
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} -c fsync=off -c max_connections=300"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.root / "log"), "-o", options, "-w", "start")
        if not self._created:
            self._run("createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", DATABASE)
            self._created = True
        return self

    def stop(self, mode: str = "fast") -> None:
        """``immediate``: as if the server crashed."""
        if self.data.exists():
            self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop")

    def remove(self) -> None:
        with contextlib.suppress(RuntimeError):  # not running
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["start"]:
        cluster = Cluster().start()
        print(cluster.url, cluster.root)
    elif sys.argv[1:2] == ["stop"] and len(sys.argv) == 3:
        root = Path(sys.argv[2])
        bin_dir = binaries()
        if bin_dir is not None and (root / "data").exists():
            prefix = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
            subprocess.run(
                [*prefix, str(bin_dir / "pg_ctl"), "-D", str(root / "data"), "-m", "fast", "stop"], check=False
            )
        shutil.rmtree(root, ignore_errors=True)
    else:
        sys.exit("usage: python -m tests.postgres start | stop DIR")
