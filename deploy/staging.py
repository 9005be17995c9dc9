"""A run's files on hosts that share no file system with the launcher, moved through each
host's exec prefix (ssh, `ip netns exec`, ...) as tar streams, like scp would.

A host with `workdir` in the topology keeps its copy of the run in WORKDIR/<run name>:

    ship(host, dest, files)      exec mkdir -p DEST; exec tar -x -C DEST -f -      (tar on stdin)
    fetch(host, src, local)      exec tar -c -C SRC -f - .                         (tar on stdout,
                                 extracted here with tarfile's "data" filter: no absolute paths,
                                 no `..`, no links out of the folder, no device files)
    remove(host, dir)            exec rm -rf DIR

The launcher ships config.json (and a trajectory file) to every such host before it starts the
roles there, fetches the supervisor's copy of the run directory back when the run ends (the
other roles write no files: their telemetry reaches the supervisor over the bus), and removes
every copy afterwards. Only plain argv is sent: `ssh HOST` joins it into one remote command
line, so paths are restricted to characters no shell treats specially (WORKDIR is checked when
the topology is read, run names are the launcher's own).
"""

from __future__ import annotations

import io
import subprocess
import sys
import tarfile
from pathlib import Path

from deploy.topology import Host, is_safe_path


class StagingError(RuntimeError):
    """A file could not be moved to or from a host; the message says which host and why."""


def _run(host: Host, argv: list[str], stdin: bytes | None = None, timeout: float = 120.0) -> bytes:
    cmd = [*host.exec_prefix, *argv]
    try:
        done = subprocess.run(cmd, input=stdin, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise StagingError(f"host {host.name}: {' '.join(cmd)}: {e}") from None
    if done.returncode != 0:
        why = done.stderr.decode(errors="replace").strip().splitlines()
        raise StagingError(
            f"host {host.name}: {' '.join(cmd)} exited with {done.returncode}"
            + (f": {why[-1]}" if why else "")
        )
    return done.stdout


def _checked(path: str) -> str:
    if not is_safe_path(path):
        raise StagingError(f"unsafe path for a remote command line: {path!r}")
    return path


def ship(host: Host, dest: str, files: dict[str, Path]) -> None:
    """Copy local files to DEST on the host, each under its name in `files` (name → local path)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, path in files.items():
            tar.add(str(path), arcname=name, recursive=False)
    _run(host, ["mkdir", "-p", _checked(dest)])
    _run(host, ["tar", "-x", "-C", _checked(dest), "-f", "-"], stdin=buf.getvalue())


def fetch(host: Host, src: str, local: Path, skip: tuple[str, ...] = ()) -> list[str]:
    """Copy the folder SRC on the host into `local` (merged; top-level names in `skip` are left
    alone, e.g. files the launcher itself writes). Returns the names of the files copied."""
    data = _run(host, ["tar", "-c", "-C", _checked(src), "-f", "-", "."], timeout=600.0)
    copied = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        members = []
        for m in tar.getmembers():
            name = m.name.removeprefix("./")
            if not name or name == "." or name.split("/")[0] in skip:
                continue
            m.name = name
            members.append(m)
            if m.isfile():
                copied.append(name)
        tar.extractall(local, members=members, filter="data")
    verify(host, src, local, copied)
    return copied


def verify(host: Host, src: str, local: Path, names: list[str]) -> None:
    """StagingError unless every file in `names` here has the SHA-256 its original has on the
    host (sha256sum there, hashlib here): a copy is trusted before the host's is deleted."""
    import hashlib

    if not names:
        return
    base = src.rstrip("/")
    paths = [_checked(f"{base}/{n}") for n in names]
    listing = _run(host, ["sha256sum", "--", *paths], timeout=600.0)
    remote = {}
    for line in listing.decode(errors="replace").splitlines():
        digest, _, path = line.partition("  ")
        remote[path.strip().removeprefix(base + "/")] = digest.strip()
    bad = [n for n in names if remote.get(n) != hashlib.sha256((local / n).read_bytes()).hexdigest()]
    if bad:
        raise StagingError(f"{len(bad)} file(s) differ from their originals on {host.name}, e.g. {bad[0]}")


def remove(host: Host, path: str) -> None:
    """Delete a folder on the host (idempotent: a missing folder is fine)."""
    _run(host, ["rm", "-rf", _checked(path)])


class RunStaging:
    """The run's folders on the hosts with a workdir (WORKDIR/<run name>), for one run: entering
    ships `files` to each (and `supervisor_files` to the supervisor's host); leaving fetches the
    supervisor's folder into the local run directory (whether the run passed or failed: a failed
    run's files are what one needs to see why) and removes every folder."""

    #: Files the launcher writes itself in the local run directory: never overwritten by a fetch.
    LOCAL_ONLY = ("logs", "pids.json", "config.json", "can")

    def __init__(
        self,
        hosts: dict[str, Host],
        supervisor_host: str,
        run_dir: Path,
        files: dict[str, Path],
        supervisor_files: dict[str, Path] | None = None,
    ):
        self.hosts, self.supervisor_host, self.run_dir = hosts, supervisor_host, run_dir
        self.files, self.supervisor_files = files, supervisor_files or {}
        self.dirs = {
            name: f"{h.workdir.rstrip('/')}/{run_dir.name}" for name, h in hosts.items() if h.workdir
        }

    def path_on(self, host: str, name: str) -> str:
        """Where file or folder `name` of the run is, as seen on `host`."""
        base = self.dirs.get(host)
        if base is None:
            return str(self.run_dir / name) if name else str(self.run_dir)
        return f"{base}/{name}" if name else base

    def __enter__(self) -> RunStaging:
        try:
            for name, folder in self.dirs.items():
                extra = self.supervisor_files if name == self.supervisor_host else {}
                ship(self.hosts[name], folder, {**self.files, **extra})
        except StagingError:
            self._remove_all()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        keep = None
        try:
            sup = self.supervisor_host
            if sup in self.dirs:
                try:
                    fetch(self.hosts[sup], self.dirs[sup], self.run_dir, skip=self.LOCAL_ONLY)
                except StagingError as e:  # the host's copy is the only one: keep it
                    keep = sup
                    print(
                        f"ddarm: could not bring the run directory back ({e}); it stays on {sup} "
                        f"at {self.dirs[sup]}",
                        file=sys.stderr,
                    )
        finally:
            self._remove_all(keep=keep)

    def _remove_all(self, keep: str | None = None) -> None:
        for name, folder in self.dirs.items():
            if name == keep:
                continue
            try:
                remove(self.hosts[name], folder)
            except StagingError as e:
                print(f"ddarm: could not remove {folder} on {name}: {e}", file=sys.stderr)
