"""A Ray head on this machine that listens on 127.0.0.1 only, with token authentication.

The loopback environment, the token settings of heads and drivers, and starting and
stopping a head; used by the tests, the benchmarks and the ``rllib`` CLI. It imports
no Ray. Why and how: docs/scaling.md, "Running on a Ray cluster".
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

LOOPBACK = "127.0.0.1"
_HEAD_TAG = "DVE_RLLIB_RAY_HEAD"


def loopback_environment() -> None:
    """Makes this process and the ones it starts keep Ray on 127.0.0.1.

    Sets RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 (inherited by ``ray start`` and the
    workers) and, if Ray is imported already, the constant Ray read it into. Only
    for processes meant for a local loopback cluster: a multi-node driver needs
    its real address.
    """
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    # Nothing leaves the machine: no usage statistics either.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # Private Ray names, listed in dve_rllib.rllib_private (its test fails if they move).
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


AUTH_MODE = "RAY_AUTH_MODE"
AUTH_MODES = ("token", "disabled")  # the values Ray 2.60 knows
TOKEN = "RAY_AUTH_TOKEN"
TOKEN_PATH = "RAY_AUTH_TOKEN_PATH"


def default_token_path() -> Path:
    """Where Ray looks for the token when neither variable names one."""
    return Path.home() / ".ray" / "auth_token"


def token_authentication(token_path: Path | None = None) -> str:
    """Turns on Ray's token authentication for this process and what it starts; returns the mode.

    ``RAY_AUTH_MODE=disabled`` in the environment is the user's opt-out and is
    kept. Otherwise the token is the user's RAY_AUTH_TOKEN or RAY_AUTH_TOKEN_PATH,
    else ``token_path`` if given, else ~/.ray/auth_token, created (owner-only) if
    missing. Ray's cached settings are refreshed if Ray is imported already.
    """
    mode = os.environ.get(AUTH_MODE, "token").strip().lower()
    if mode == "disabled":
        return mode
    if mode not in AUTH_MODES:
        raise ValueError(
            f"{AUTH_MODE}={os.environ[AUTH_MODE]!r}: allowed are {', '.join(AUTH_MODES)}"
        )
    os.environ[AUTH_MODE] = "token"
    if token_path is not None and not os.environ.get(TOKEN) and not os.environ.get(TOKEN_PATH):
        os.environ[TOKEN_PATH] = str(token_path)
    if not token_available():
        write_new_token(_token_file())
    _refresh_ray_auth_settings()
    return "token"


def token_available() -> bool:
    """True when RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token gives a token."""
    if os.environ.get(TOKEN):
        return True
    path = _token_file()
    return path.is_file() and bool(path.read_text().strip())


def _token_file() -> Path:
    """The token file Ray reads when RAY_AUTH_TOKEN is unset."""
    return Path(os.environ.get(TOKEN_PATH) or default_token_path())


def joining_authentication() -> str:
    """The mode of a driver that joins a running cluster by address; returns it.

    Ray turns token auth on by itself only for ``address="auto"``; a driver
    given "HOST:PORT" with RAY_AUTH_MODE unset connects without a token and
    a token-auth head (every head this project starts) refuses it. So, as
    Ray does for "auto": with no mode chosen and a token at hand, use it.
    """
    if AUTH_MODE in os.environ:
        return os.environ[AUTH_MODE].strip().lower()
    if not token_available():
        return "disabled"
    os.environ[AUTH_MODE] = "token"
    _refresh_ray_auth_settings()
    return "token"


def write_new_token(path: Path) -> None:
    """Writes a new random token to ``path``, readable by its owner only."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        os.fchmod(descriptor, 0o600)  # also when the file existed (empty)
        file.write(secrets.token_hex(32))


def _refresh_ray_auth_settings() -> None:
    # Private Ray names, listed in dve_rllib.rllib_private.
    raylet = sys.modules.get("ray._raylet")
    if raylet is None:
        return  # Ray reads the environment when it is imported
    raylet.Config.initialize("")
    raylet.AuthenticationTokenLoader.instance().reset_cache()


def is_loopback_address(address: str) -> bool:
    """True for "127.x.y.z:PORT", "localhost:PORT", "[::1]:PORT" (also with a scheme)."""
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


def _ray_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ray.scripts.scripts", *args]


@dataclass
class LocalHead:
    """A running head: its address and the temp dir that names its processes."""

    address: str
    temp_dir: str

    def pids(self) -> list[int]:
        """The processes of this head: GCS, raylet, agents, workers."""
        return _pids_of_head(self.temp_dir)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stops this head's processes only (``ray stop`` would stop every Ray on the machine)."""
        pids = self.pids()
        for pid in pids:
            _signal(pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(_alive(pid) for pid in pids):
            time.sleep(0.2)
        for pid in pids:
            if _alive(pid):
                _signal(pid, signal.SIGKILL)
        shutil.rmtree(self.temp_dir, ignore_errors=True)


def start_local_head(num_cpus: int = 2, port: int | None = None, num_gpus: int = 0) -> LocalHead:
    """Starts a Ray head with ``num_cpus`` CPUs and ``num_gpus`` GPUs, bound to 127.0.0.1."""
    loopback_environment()
    port = port or free_port()
    # A private temp dir (short: unix socket paths under it must stay below
    # 108 characters). Its name also tags the environment of `ray start`,
    # which every process of this head inherits (workers and agents rename
    # themselves, so their command lines do not tell), so stop() finds them.
    temp_dir = tempfile.mkdtemp(prefix="dve_ray_", dir="/tmp")
    token_authentication()
    env = {**os.environ, _HEAD_TAG: temp_dir}
    head = LocalHead(address=f"{LOOPBACK}:{port}", temp_dir=temp_dir)
    try:
        completed = subprocess.run(
            _ray_cli(
                "start",
                "--head",
                f"--num-cpus={num_cpus}",
                f"--num-gpus={num_gpus}",
                f"--node-ip-address={LOOPBACK}",
                f"--port={port}",
                f"--temp-dir={temp_dir}",
                "--include-dashboard=false",
                "--disable-usage-stats",
            ),
            capture_output=True,
            text=True,
            env=env,
        )
    except BaseException:
        # Interrupted (a signal turned into SystemExit, KeyboardInterrupt):
        # what `ray start` had started already would outlive this process.
        head.stop()
        raise
    if completed.returncode != 0:
        head.stop()
        raise RuntimeError(f"ray start failed:\n{completed.stdout}\n{completed.stderr}")
    return head


def _pids_of_head(temp_dir: str) -> list[int]:
    tag = f"{_HEAD_TAG}={temp_dir}".encode()
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            environ = (proc / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if tag in environ:
            pids.append(int(proc.name))
    return pids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers signal 0; treat it as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
