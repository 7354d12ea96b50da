"""A real single-node Slurm cluster for the fleet's tests: munged, slurmctld and slurmd from Debian's packages
(``slurm-wlm``, ``munge``; ``make sysdeps`` installs them), started in a private folder with their own key,
socket, ports and state, without accounting, and stopped afterwards (docs/operations.md, "On a Slurm cluster").

:func:`single_node_cluster` yields the environment that points ``srun`` at it (``SLURM_CONF``); the daemons run
as root (this machine's CI runs the suite as root); :func:`unavailable` says why a cluster cannot be started here.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

PROGRAMS = ("munged", "slurmctld", "slurmd", "srun", "sinfo", "scontrol")
READY_TIMEOUT_S = 60.0


def unavailable() -> str:
    """Why a single-node cluster cannot be started here ('' when it can)."""
    missing = [p for p in PROGRAMS if shutil.which(p) is None]
    if missing:
        return (f"Slurm is not installed ({', '.join(missing)} missing): make sysdeps installs Debian's slurm-wlm "
                "and munge")
    if os.geteuid() != 0:
        return "a single-node Slurm's slurmd runs jobs as root: run the suite as root (as CI does)"
    return ""


def _config(folder: Path, host: str, socket_path: Path, ports: tuple[int, int]) -> str:
    memory_mb = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 20 * 0.9)
    return "\n".join([
        "ClusterName=towerinspect", f"SlurmctldHost={host}", "SlurmUser=root", "SlurmdUser=root",
        f"SlurmctldPort={ports[0]}", f"SlurmdPort={ports[1]}",
        "AuthType=auth/munge", "CredType=cred/munge", f"AuthInfo=socket={socket_path}",
        f"StateSaveLocation={folder}/state", f"SlurmdSpoolDir={folder}/spool",
        f"SlurmctldPidFile={folder}/slurmctld.pid", f"SlurmdPidFile={folder}/slurmd.pid",
        f"SlurmctldLogFile={folder}/slurmctld.log", f"SlurmdLogFile={folder}/slurmd.log",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "MpiDefault=none", "SwitchType=switch/none",
        "JobAcctGatherType=jobacct_gather/none", "AccountingStorageType=accounting_storage/none",
        "SelectType=select/cons_tres", "SelectTypeParameters=CR_Core_Memory", "SchedulerType=sched/backfill",
        "ReturnToService=2", "SlurmctldTimeout=30", "SlurmdTimeout=30", "InactiveLimit=0", "KillWait=5",
        "MinJobAge=300", "SlurmctldDebug=info",
        f"NodeName={host} CPUs={os.cpu_count()} RealMemory={memory_mb} State=UNKNOWN",
        f"PartitionName=fleet Nodes={host} Default=YES MaxTime=INFINITE State=UP", ""])


def _free_ports() -> tuple[int, int]:
    with socket.socket() as a, socket.socket() as b:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        return a.getsockname()[1], b.getsockname()[1]


def _stop(pid_file: Path) -> None:
    try:
        pid = int(pid_file.read_text().split()[0])
        os.kill(pid, signal.SIGTERM)
    except (OSError, ValueError, IndexError):
        return
    for _ in range(100):
        try:
            os.kill(pid, 0)
        except OSError:
            return
        time.sleep(0.1)


@contextlib.contextmanager
def single_node_cluster(folder: Path):
    """munged, slurmctld and slurmd on this machine, one partition of its cores; yields ``srun``'s environment."""
    folder = Path(folder)
    for sub in ("state", "spool", "munge"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    key, socket_path = folder / "munge" / "munge.key", folder / "munge" / "munge.socket"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    host = socket.gethostname().split(".")[0]
    conf = folder / "slurm.conf"
    conf.write_text(_config(folder, host, socket_path, _free_ports()))
    env = dict(os.environ, SLURM_CONF=str(conf))
    pids = [folder / "slurmd.pid", folder / "slurmctld.pid", folder / "munge" / "munged.pid"]
    try:
        subprocess.run(["munged", "--force", f"--key-file={key}", f"--socket={socket_path}",
                        f"--pid-file={pids[2]}", f"--log-file={folder / 'munge' / 'munged.log'}",
                        f"--seed-file={folder / 'munge' / 'munged.seed'}"], check=True, env=env)
        subprocess.run(["slurmctld", "-f", str(conf)], check=True, env=env)
        subprocess.run(["slurmd", "-f", str(conf)], check=True, env=env)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True).stdout
            if state.strip() == "idle":
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"the single-node Slurm did not become idle in {READY_TIMEOUT_S:g} s "
                                   f"(sinfo: {state.strip()!r}; logs in {folder})")
            time.sleep(0.5)
        yield env
    finally:
        for pid_file in pids:
            _stop(pid_file)


def allocated_jobs(folder: Path) -> int:
    """How many jobs the cluster's controller allocated resources to (its log)."""
    log = Path(folder) / "slurmctld.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    return sum("_slurm_rpc_allocate_resources JobId=" in line for line in text.splitlines())
