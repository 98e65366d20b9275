"""A throwaway PostgreSQL server from the machine's installed server binaries, for the fleet bench
and the tests: ``initdb`` in a temporary folder, ``pg_ctl`` on a free loopback port, as an
unprivileged user when this process is root (PostgreSQL refuses to run as root), removed afterwards.

Nothing here is a production set-up: ``trust`` authentication on 127.0.0.1 only, and ``fsync``
off (a killed server process still loses nothing committed: what it wrote is in the operating
system's cache; only a power loss would need the fsyncs).
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path
from types import TracebackType

#: where Debian's ``postgresql`` package puts the server binaries (not on PATH)
DEBIAN_BINARIES = "/usr/lib/postgresql/*/bin"
#: the user the server runs as when this process is root
UNPRIVILEGED_USER = "nobody"
SUPERUSER = "postgres"
START_TIMEOUT_S = 120


class ServerError(RuntimeError):
    """The server binaries are missing, or the server could not be set up or started."""


def server_binaries() -> Path | None:
    """The folder holding ``initdb``, ``pg_ctl`` and ``postgres``: PATH first, then Debian's layout (newest)."""
    found = shutil.which("initdb")
    candidates = [Path(found).resolve().parent] if found else []
    candidates += sorted((Path(p) for p in glob.glob(DEBIAN_BINARIES)), key=lambda p: _major(p), reverse=True)
    for folder in candidates:
        if all((folder / name).is_file() for name in ("initdb", "pg_ctl", "postgres")):
            return folder
    return None


def _major(folder: Path) -> int:
    try:
        return int(folder.parent.name)
    except ValueError:
        return 0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


class PostgresServer:
    """``with PostgresServer() as server: server.url("mymap")``; ``restart`` crashes and restarts it."""

    def __init__(self, binaries: Path | None = None, port: int | None = None) -> None:
        found = binaries or server_binaries()
        if found is None:
            raise ServerError("no PostgreSQL server binaries (initdb, pg_ctl) on PATH or in " + DEBIAN_BINARIES)
        self.binaries = found
        self.port = port or free_port()
        self.root = Path(tempfile.mkdtemp(prefix="dmc_postgres_"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self._user = pwd.getpwnam(UNPRIVILEGED_USER) if os.geteuid() == 0 else None
        if self._user is not None:
            os.chown(self.root, self._user.pw_uid, self._user.pw_gid)
        self._running = False

    def url(self, map_name: str, database: str = SUPERUSER) -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{database}?map={map_name}"

    def _run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        kwargs = {}
        if self._user is not None:
            kwargs = {"user": self._user.pw_uid, "group": self._user.pw_gid, "extra_groups": []}
        result = subprocess.run(
            [str(self.binaries / args[0]), *args[1:]], capture_output=True, text=True, cwd=self.root,
            timeout=START_TIMEOUT_S, env={**os.environ, "LC_ALL": "C"}, **kwargs,
        )  # fmt: skip
        if check and result.returncode != 0:
            log = self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""
            raise ServerError(f"{args[0]} failed ({result.returncode}): {result.stderr.strip()}\n{log}")
        return result

    def start(self) -> PostgresServer:
        if not self.data.exists():
            self._run("initdb", "-D", str(self.data), "-U", SUPERUSER, "--auth=trust", "-E", "UTF8", "--no-sync")
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=200"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w", "-t",
                  str(START_TIMEOUT_S), "start")  # fmt: skip
        self._running = True
        return self

    def stop(self, mode: str = "fast") -> None:
        """``mode`` immediate is a crash: the server exits at once, recovery replays its log on start."""
        if self._running:
            self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop", check=False)
            self._running = False

    def restart(self, mode: str = "immediate") -> None:
        self.stop(mode)
        self.start()

    def remove(self) -> None:
        self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> PostgresServer:
        try:
            return self.start()
        except BaseException:
            self.remove()
            raise

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.remove()
