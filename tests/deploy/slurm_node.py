"""A real one-node Slurm cluster on loopback, for the Slurm recipe's tests and benchmark.

``munged`` with a generated key, ``slurmctld`` and ``slurmd`` in the foreground from a generated
``slurm.conf`` (this host the only node, ``CPUs=2``, ``select/cons_tres``, ``proctrack/linuxproc``,
``task/none``), every file under one folder and every port on 127.0.0.1. The daemons are stopped by
their own pids; nothing else on the machine is touched. Needs root (Slurm's daemons and munge's
socket checks) and Debian's ``slurm-wlm`` and ``munge``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

DAEMONS = ("munged", "slurmctld", "slurmd")
TOOLS = ("sbatch", "squeue", "scancel", "sinfo")


def unavailable() -> str | None:
    """Why a one-node Slurm cannot start here, or None when it can."""
    if os.geteuid() != 0:
        return "a one-node Slurm needs root (slurmd and munged run as root here)"
    missing = [p for p in DAEMONS + TOOLS if shutil.which(p) is None
               and not Path("/usr/sbin", p).exists()]
    if missing:
        return f"Slurm is not installed (missing {', '.join(missing)}): apt-get install slurm-wlm munge"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _exe(name: str) -> str:
    return shutil.which(name) or str(Path("/usr/sbin", name))


@dataclass
class SlurmNode:
    """A running one-node cluster: ``env`` is what a Slurm client needs (``SLURM_CONF``)."""

    root: Path
    conf: Path
    node: str
    partition: str = "debug"
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    @property
    def env(self) -> dict[str, str]:
        return {"SLURM_CONF": str(self.conf)}

    def run(self, *args: str, check: bool = True) -> str:
        """A Slurm client command against this cluster; its stdout."""
        out = subprocess.run(list(args), env={**os.environ, **self.env}, capture_output=True,
                             text=True, timeout=60, check=False)
        if check and out.returncode:
            raise RuntimeError(f"{' '.join(args)}: {out.stderr.strip()}")
        return out.stdout

    def jobs(self) -> list[tuple[str, str, str]]:
        """(job id, name, state) of every job in the queue."""
        text = self.run("squeue", "-h", "-o", "%i|%j|%T")
        return [tuple(line.split("|")) for line in text.splitlines() if line.strip()]  # type: ignore[misc]

    def stop(self) -> None:
        """Cancel every job of this cluster, then stop its daemons by their own pids."""
        if self.procs.get("slurmctld") and self.procs["slurmctld"].poll() is None:
            self.run("scancel", "--full", "--partition", self.partition, check=False)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and self.jobs():
                time.sleep(0.5)
        for name in ("slurmd", "slurmctld", "munged"):
            p = self.procs.pop(name, None)
            if p is None or p.poll() is not None:
                continue
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def _wait_for(what: str, ok, procs: dict[str, subprocess.Popen], logs: Path, timeout_s: float) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited ({p.returncode}): "
                                   + (logs / f"{name}.log").read_text(errors="replace")[-2000:])
        if ok():
            return
        time.sleep(0.2)
    raise RuntimeError(f"Slurm: {what} not ready after {timeout_s:.0f} s")


def start(root: Path, cpus: int = 2, real_memory_mb: int = 16000, timeout_s: float = 60) -> SlurmNode:
    """Start munged, slurmctld and slurmd for a one-node cluster with its files under ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    for sub in ("munge", "state", "spool", "logs"):
        (root / sub).mkdir(exist_ok=True)
    logs = root / "logs"
    os.chmod(root / "munge", 0o700)
    key = root / "munge" / "munge.key"
    key.write_bytes(secrets.token_bytes(128))
    os.chmod(key, 0o400)
    msock = root / "munge" / "munge.socket"
    node = socket.gethostname().split(".")[0]
    ctld_port, d_port = _free_port(), _free_port()
    conf = root / "slurm.conf"
    conf.write_text(f"""\
ClusterName=furnace-test
SlurmctldHost={node}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={d_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={msock}
CredType=cred/munge
StateSaveLocation={root / 'state'}
SlurmdSpoolDir={root / 'spool'}
SlurmctldPidFile={root / 'slurmctld.pid'}
SlurmdPidFile={root / 'slurmd.pid'}
SlurmctldLogFile={logs / 'slurmctld.log'}
SlurmdLogFile={logs / 'slurmd.log'}
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SchedulerParameters=sched_interval=1
MessageTimeout=30
KillWait=5
InactiveLimit=0
MinJobAge=30
NodeName={node} NodeAddr=127.0.0.1 NodeHostname={node} CPUs={cpus} RealMemory={real_memory_mb} State=UNKNOWN
PartitionName=debug Nodes={node} Default=YES MaxTime=INFINITE State=UP
""")
    procs: dict[str, subprocess.Popen] = {}
    env = {**os.environ, "SLURM_CONF": str(conf)}
    cluster = SlurmNode(root, conf, node, procs=procs)
    try:
        with open(logs / "munged.err", "wb") as err:
            procs["munged"] = subprocess.Popen(
                [_exe("munged"), "--foreground", "--force", f"--socket={msock}", f"--key-file={key}",
                 f"--pid-file={root / 'munge' / 'munged.pid'}", f"--seed-file={root / 'munge' / 'seed'}",
                 f"--log-file={logs / 'munged.log'}"],
                stdout=subprocess.DEVNULL, stderr=err)
        _wait_for("munged", msock.exists, procs, logs, timeout_s)
        procs["slurmctld"] = subprocess.Popen([_exe("slurmctld"), "-D", "-i", "-f", str(conf)], env=env,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs["slurmd"] = subprocess.Popen([_exe("slurmd"), "-D", "-N", node, "-f", str(conf)], env=env,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def idle() -> bool:
            out = subprocess.run(["sinfo", "-h", "-N", "-o", "%T"], env=env, capture_output=True,
                                 text=True, check=False)
            return out.returncode == 0 and out.stdout.strip() == "idle"

        _wait_for("the node idle", idle, procs, logs, timeout_s)
    except BaseException:
        cluster.stop()
        raise
    return cluster
