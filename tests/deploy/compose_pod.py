"""Compose's services as local processes, the way compose would run them, without images.

Every service runs in one private network namespace (only loopback; the service names resolve to
127.0.0.1 through a bind-mounted ``/etc/hosts``, as on compose's network) and in a mount namespace
of its own that mounts its volumes at their container paths, read-only where the compose file says
``:ro``, and a private ``/tmp``. So a recipe's absolute paths, host names and ports are used as
written, and a write to a read-only volume fails as it would in a container. Needs root and
util-linux's ``unshare``/``nsenter`` (and ``ip``); every container path must be under ``/srv``,
which a tmpfs covers in each service's namespace (the host's ``/srv`` is never written).
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path


def unavailable() -> str | None:
    """Why the pod cannot run here, or None."""
    if os.geteuid() != 0:
        return "compose's services run in namespaces of their own, which needs root"
    missing = [t for t in ("unshare", "nsenter", "ip") if shutil.which(t) is None]
    if missing:
        return f"missing {', '.join(missing)} (util-linux, iproute2)"
    return None


@dataclass(frozen=True)
class Mount:
    source: Path
    target: str
    read_only: bool


def parse_volume(spec: str, compose_dir: Path, named: Path) -> Mount:
    """A compose short-syntax volume (``name:/path[:ro]`` or ``./dir:/path[:ro]``) on this host:
    named volumes are folders under ``named``, bind mounts are relative to the compose file."""
    parts = spec.split(":")
    source, target = parts[0], parts[1]
    ro = len(parts) > 2 and "ro" in parts[2].split(",")
    if not target.startswith("/srv/"):
        raise ValueError(f"volume {spec!r}: the pod mounts volumes under /srv only")
    if source.startswith((".", "/")):
        src = (compose_dir / source).resolve()
    else:
        src = named / source
        src.mkdir(parents=True, exist_ok=True)
    return Mount(src, target, ro)


@dataclass
class Pod:
    root: Path
    hosts: tuple[str, ...]
    holder: subprocess.Popen | None = None
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self) -> Pod:
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "hosts").write_text("127.0.0.1 localhost " + " ".join(self.hosts) + "\n")
        # the network namespace lives as long as this one process
        self.holder = subprocess.Popen(["unshare", "--net", "sleep", "3600"])
        mine = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 10
        while os.readlink(f"/proc/{self.holder.pid}/ns/net") == mine:
            if time.monotonic() > deadline:
                raise RuntimeError("no network namespace")
            time.sleep(0.02)
        subprocess.run([*self.enter(), "ip", "link", "set", "lo", "up"], check=True, timeout=30)
        return self

    def enter(self) -> list[str]:
        assert self.holder is not None
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net"]

    def command(self, argv: list[str], mounts: list[Mount], private_tmp: bool = True) -> list[str]:
        """``argv`` inside the pod's network and a new mount namespace with ``mounts``."""
        steps = ["set -e", "mount -t tmpfs tmpfs /srv"]
        for m in mounts:
            steps.append(f"mkdir -p {shlex.quote(m.target)}")
            ro = "-o ro " if m.read_only else ""
            steps.append(f"mount --bind {ro}{shlex.quote(str(m.source))} {shlex.quote(m.target)}")
        steps.append(f"mount --bind {shlex.quote(str(self.root / 'hosts'))} /etc/hosts")
        if private_tmp:  # last: the binds above may come from the host's /tmp
            steps.append("mount -t tmpfs tmpfs /tmp")
        steps.append('exec "$@"')
        return [*self.enter(), "unshare", "--mount", "sh", "-c", "; ".join(steps), "sh", *argv]

    def spawn(self, name: str, argv: list[str], env: dict[str, str], mounts: list[Mount]) -> subprocess.Popen:
        log = open(self.root / f"{name}.log", "wb")  # noqa: SIM115
        p = subprocess.Popen(self.command(argv, mounts), env=env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.procs[name] = p
        return p

    def run(self, argv: list[str], env: dict[str, str], mounts: list[Mount], timeout_s: float,
            private_tmp: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(self.command(argv, mounts, private_tmp), env=env, capture_output=True,
                              text=True, timeout=timeout_s, check=False)

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")

    def stop(self) -> None:
        """Stop the services (by their pids, newest first), then the namespace's holder."""
        for name in reversed(list(self.procs)):
            p = self.procs.pop(name)
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
        if self.holder is not None and self.holder.poll() is None:
            self.holder.terminate()
            self.holder.wait(timeout=10)
