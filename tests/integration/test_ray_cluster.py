"""The tests' Ray cluster listens on loopback only (every socket of every head process)."""

import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

LISTEN = "0A"
LOOPBACK_V4 = "0100007F"  # 127.0.0.1, little-endian hex as in /proc/net/tcp
LOOPBACK_V6 = {"00000000000000000000000001000000", "0000000000000000FFFF00000100007F"}


def _listening_sockets() -> dict[str, str]:
    """socket inode -> local address hex, for every TCP socket in LISTEN state."""
    sockets = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == LISTEN:
                sockets[inode] = local.split(":")[0]
    return sockets


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    try:
        for fd in os.scandir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(fd.path)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[len("socket:[") : -1])
    except OSError:
        pass
    return inodes


def test_every_ray_port_listens_on_127_0_0_1(ray_session):
    import ray

    @ray.remote
    def touch():
        return os.getpid()

    worker_pid = ray.get(touch.remote())  # a worker exists and is part of the head
    pids = ray_session.pids()
    assert worker_pid in pids
    listening = _listening_sockets()
    addresses = {
        inode: listening[inode]
        for pid in pids
        for inode in _socket_inodes(pid)
        if inode in listening
    }
    assert len(addresses) >= 3  # GCS, raylet, object manager at least
    not_loopback = {
        inode: addr
        for inode, addr in addresses.items()
        if addr != LOOPBACK_V4 and addr not in LOOPBACK_V6
    }
    assert not not_loopback, f"Ray sockets listening beyond loopback: {not_loopback}"
    assert ray_session.address.startswith("127.0.0.1:")
    assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}
