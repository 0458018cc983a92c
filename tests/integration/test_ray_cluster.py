"""The tests' Ray cluster listens on loopback only and refuses drivers without its token."""

import os
import subprocess
import sys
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


# --- token authentication ---

_DRIVER = "import ray; ray.init(address={address!r}); print('connected', ray.get(ray.put(7)))"
# What Ray 2.60's driver reports when the GCS refuses its token (missing or wrong):
# ray.exceptions.AuthenticationError: RPC error: InvalidAuthToken: Authentication token ...
AUTH_REFUSAL = "AuthenticationError: RPC error: InvalidAuthToken: Authentication token is missing"


def _with_token() -> dict[str, str]:
    """The auth settings of a driver that has this session's token."""
    token = Path(os.environ["RAY_AUTH_TOKEN_PATH"]).read_text().strip()
    return {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token}


def _driver(address: str, env: dict[str, str], home: Path) -> "subprocess.CompletedProcess[str]":
    """A fresh driver process that joins ``address`` with exactly ``env``'s auth settings."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    # A refused driver retries for about 20 s by default; 3 tries tell as much.
    base.update(RAY_NUM_REDIS_GET_RETRIES="3", RAY_gcs_server_port_wait_time_s="3")
    return subprocess.run(
        [sys.executable, "-c", _DRIVER.format(address=address)],
        env={**base, "HOME": str(home), **env},  # HOME: no ~/.ray/auth_token to fall back on
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_the_head_uses_token_authentication(ray_cluster):
    assert os.environ.get("RAY_AUTH_MODE") == "token", (
        "RAY_AUTH_MODE=disabled was typed for this test session: the head runs without a token"
    )
    # The GCS and the raylet are the servers a driver talks to; workers get an
    # environment of the raylet's making, so they are not checked here.
    environments = []
    for pid in ray_cluster.pids():
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes()
            if b"gcs_server" in command or b"raylet" in command.split(b"\0")[0]:
                environments.append(Path(f"/proc/{pid}/environ").read_bytes().split(b"\0"))
        except OSError:
            continue
    assert len(environments) >= 2  # the GCS and the raylet
    assert all(b"RAY_AUTH_MODE=token" in env for env in environments)


@pytest.mark.parametrize(
    "auth",
    [
        pytest.param({}, id="no-mode-no-token"),
        pytest.param({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "0" * 64}, id="wrong-token"),
    ],
)
def test_a_driver_without_the_token_is_refused(ray_cluster, tmp_path, auth):
    completed = _driver(ray_cluster.address, auth, tmp_path)
    assert completed.returncode != 0
    assert "connected" not in completed.stdout
    # The GCS's own refusal of the token, not "Failed to connect", which a wrong
    # address or a dead head gives as well.
    assert AUTH_REFUSAL in completed.stderr, completed.stderr[-2000:]
    # The same address with the token connects: the refusal is the token's.
    allowed = _driver(ray_cluster.address, _with_token(), tmp_path)
    assert allowed.returncode == 0 and "connected 7" in allowed.stdout, allowed.stderr[-2000:]
    assert AUTH_REFUSAL not in allowed.stderr


def test_a_driver_with_the_token_connects(ray_cluster, tmp_path):
    completed = _driver(ray_cluster.address, _with_token(), tmp_path)
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert "connected 7" in completed.stdout


def test_a_head_start_interrupted_after_ray_start_leaves_no_process(monkeypatch):
    """SIGTERM (as SystemExit) or Ctrl-C during start_local_head stops what `ray start` started."""
    from dve_rllib.local_ray import head as ray_local

    real_run, started = subprocess.run, {}

    def run_then_interrupt(args, **kwargs):
        done = real_run(args, **kwargs)  # the head's processes are up now
        started["temp_dir"] = next(a.split("=", 1)[1] for a in args if a.startswith("--temp-dir="))
        started["pids"] = ray_local.LocalHead("unused", started["temp_dir"]).pids()
        assert done.returncode == 0, done.stderr
        raise KeyboardInterrupt

    monkeypatch.setattr(ray_local.subprocess, "run", run_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        ray_local.start_local_head(num_cpus=1)
    assert started["pids"], "ray start left no process to stop"
    assert not ray_local.LocalHead("unused", started["temp_dir"]).pids()
    assert not Path(started["temp_dir"]).exists()
