"""What the ``rllib`` commands share: exit statuses, error output, parent parsers.

Parent parsers (``argparse`` ``parents=[...]``) keep one definition of each
flag that several commands take. Each is built by a function, because
argparse copies the actions of a parent into every child.
"""

from __future__ import annotations

import argparse
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.checkpoint.loading import CheckpointError, verify_checkpoint
from dve_rllib.experiments import ExperimentError
from dve_rllib.experiments.console import print_error as print_error  # the library's lines
from dve_rllib.experiments.console import print_warning as print_warning
from dve_rllib.local_ray.head import (
    AUTH_MODE,
    AUTH_MODES,
    LOOPBACK,
    is_loopback_address,
    joining_authentication,
    loopback_environment,
    token_authentication,
)

# Ray is imported inside init_ray only: building the parser must not import it.

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad command-line input that no library function reports: exit status 2."""


#: Errors that mean bad input (a path, key or value named in the message): exit status 2.
USAGE_ERRORS: tuple[type[Exception], ...] = (
    UsageError,
    AnalysisError,
    CheckpointError,
    ExperimentError,
)


def ray_parent() -> argparse.ArgumentParser:
    """``--ray-address``, ``--ray-num-cpus``, ``--ray-num-gpus``: which Ray to use."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("Ray")
    group.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="join a running Ray cluster (ray.init(address=ADDR), e.g. 'auto' or "
        "127.0.0.1:6379) instead of starting a local one on 127.0.0.1",
    )
    group.add_argument(
        "--ray-num-cpus",
        type=positive_int,
        metavar="N",
        help="CPUs of the local Ray instance (default: all of this machine's)",
    )
    group.add_argument(
        "--ray-num-gpus",
        type=non_negative_int,
        metavar="N",
        help="GPUs of the local Ray instance (default: those Ray detects)",
    )
    return parent


def prepare_ray(args: argparse.Namespace) -> None:
    """Checks the Ray flags before anything starts; keeps a local Ray on 127.0.0.1.

    Call it before Ray is initialised and before the work is validated. A local
    instance, or a cluster joined on a loopback address, gets the loopback environment.
    """
    mode = os.environ.get(AUTH_MODE)
    if mode is not None and mode.strip().lower() not in AUTH_MODES:
        raise UsageError(
            f"environment variable {AUTH_MODE}={mode!r}: allowed are {', '.join(AUTH_MODES)}"
        )
    if args.ray_address is not None and (
        args.ray_num_cpus is not None or args.ray_num_gpus is not None
    ):
        raise UsageError(
            "--ray-num-cpus/--ray-num-gpus size the local Ray instance; a cluster joined "
            "with --ray-address has its own resources"
        )
    if args.ray_address is not None:
        probe_ray_address(args.ray_address)
    if args.ray_address is None or is_loopback_address(args.ray_address):
        loopback_environment()


#: Seconds --ray-address may take to show it is a Ray head (resolve, connect, the GCS's
#: first answer): ray.init would retry a silent or wrong address for minutes.
RAY_ADDRESS_PROBE_S = 5.0

#: What an HTTP/2 client sends first (RFC 9113, 3.4): the preface and an
#: empty SETTINGS frame. Ray's GCS and its client server are gRPC servers,
#: which answer with a SETTINGS frame of their own.
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_HTTP2_SETTINGS = 4


def probe_ray_address(address: str) -> None:
    """UsageError unless a Ray head's GCS answers at `address` within RAY_ADDRESS_PROBE_S.

    `address` is HOST:PORT, ray://HOST:PORT (Ray Client) or a word Ray
    resolves itself ('auto', 'local'), which is left to ray.init. The probe
    speaks the first step of gRPC (HTTP/2 settings), which needs no token,
    so a head with token authentication passes it and ray.init says the rest.
    """
    text = address.strip()
    if "://" in text:
        scheme, _, text = text.partition("://")
        if scheme != "ray":
            raise UsageError(
                f"--ray-address {address!r}: unknown scheme {scheme + '://'!r}; give HOST:PORT "
                "(the head's GCS address), ray://HOST:PORT (Ray Client) or 'auto'"
            )
    if text in ("auto", "local") and "://" not in address:
        return
    host, sep, port_text = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise UsageError(
            f"--ray-address {address!r}: expected HOST:PORT (e.g. 127.0.0.1:6379, the head's "
            "GCS address), ray://HOST:PORT or 'auto'"
        )
    reached, problem = _gcs_problem(host, int(port_text), time.monotonic() + RAY_ADDRESS_PROBE_S)
    if problem and not reached:
        raise UsageError(
            f"--ray-address {address}: no Ray head answers at {host}:{port_text} "
            f"({problem}, waited at most {RAY_ADDRESS_PROBE_S:g} s); start one with "
            "'ray start --head' or give the address it printed"
        )
    if problem:
        raise UsageError(
            f"--ray-address {address}: {host}:{port_text} is not a Ray head's GCS ({problem}, "
            f"waited at most {RAY_ADDRESS_PROBE_S:g} s); give the address 'ray start --head' "
            "printed (port 6379 unless --port was given)"
        )


def _gcs_problem(host: str, port: int, deadline: float) -> tuple[bool, str | None]:
    """(whether something accepted a connection, why it is not a gRPC server), by `deadline`.

    The problem is None for a server that answers with HTTP/2 settings in time.
    """
    try:
        addresses = _resolve(host, port, deadline)
    except OSError as err:
        return False, err.strerror or str(err)
    if not addresses:
        return False, "the host name did not resolve in time"
    connection, problem = _connect(addresses, deadline)
    if connection is None:
        return False, problem
    with connection:
        if _env_flag("RAY_USE_TLS"):
            return True, None  # a TLS GCS wants a TLS handshake first; ray.init makes it
        header = b""  # the first frame's header: length 3 bytes, type 1, flags 1, stream id 4
        try:
            connection.sendall(_HTTP2_PREFACE)
            while len(header) < 9:
                connection.settimeout(max(deadline - time.monotonic(), 0.01))
                chunk = connection.recv(9 - len(header))
                if not chunk:
                    return True, "it closed the connection without a gRPC answer"
                header += chunk
        except TimeoutError:
            return True, "it accepted the connection but sent no gRPC answer"
        except OSError as err:
            return True, f"the connection failed after it was accepted: {err.strerror or err}"
    if header[3] != _HTTP2_SETTINGS:
        return True, f"it answered {header!r}, which is not gRPC"
    return True, None


def _connect(addresses: list[tuple[Any, ...]], deadline: float) -> tuple[Any, str]:
    """(a socket connected to the first address that accepts, or None, and why not).

    Every address in turn, as socket.create_connection does ('localhost'
    may give ::1 first and a head that listens on 127.0.0.1 only).
    """
    problem = "no address"
    for family, kind, protocol, _, sockaddr in addresses:
        connection = socket.socket(family, kind, protocol)
        try:
            connection.settimeout(max(deadline - time.monotonic(), 0.01))
            connection.connect(sockaddr)
            return connection, ""
        except TimeoutError:
            problem = "timed out"
        except OSError as err:
            problem = err.strerror or str(err)
        connection.close()
        if time.monotonic() >= deadline:
            break
    return None, problem


def _resolve(host: str, port: int, deadline: float) -> list[tuple[Any, ...]]:
    """getaddrinfo bounded by `deadline` ([] if it has not answered by then).

    The resolver has no timeout of its own (a broken DNS server makes it
    wait for tens of seconds), so it runs in a daemon thread this process
    does not wait for.
    """
    result: list[Any] = []

    def lookup() -> None:
        try:
            result.append(socket.getaddrinfo(host, port, type=socket.SOCK_STREAM))
        except OSError as err:
            result.append(err)

    thread = threading.Thread(target=lookup, name="ray-address-lookup", daemon=True)
    thread.start()
    thread.join(max(deadline - time.monotonic(), 0.01))
    if not result:
        return []
    if isinstance(result[0], OSError):
        raise result[0]
    return result[0]


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def init_ray(args: argparse.Namespace, **init_kwargs: Any) -> None:
    """Joins the cluster at --ray-address, or starts a new local Ray instance on 127.0.0.1.

    ``address="local"``: a plain ``ray.init()`` would silently join any cluster
    that ``ray start`` left running on this machine. The token settings are
    ``dve_rllib.local_ray.head``'s (docs/cli.md).
    """
    import ray

    if args.ray_address is not None:
        joining_authentication()
        ray.init(address=args.ray_address, **init_kwargs)
        return
    token_authentication()
    ray.init(
        address="local",
        num_cpus=args.ray_num_cpus,
        num_gpus=args.ray_num_gpus,
        _node_ip_address=LOOPBACK,
        include_dashboard=False,
        **init_kwargs,
    )


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


# --- analysis commands ---
# Flags that ``rllib evaluate``, ``rllib results`` and the ``rllib analyze``
# commands share; each function takes what differs between the commands.


def checkpoint_parent(help: str) -> argparse.ArgumentParser:
    """The ``CHECKPOINT`` positional: an RLlib checkpoint directory."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("checkpoint", type=Path, metavar="CHECKPOINT", help=help)
    return parent


def trust_checkpoint_parent() -> argparse.ArgumentParser:
    """``--trust-checkpoint``: load a checkpoint that fails verification, with a warning."""
    parent = argparse.ArgumentParser(add_help=False)
    add_trust_checkpoint(parent)
    return parent


def add_trust_checkpoint(parser: argparse.ArgumentParser, what: str = "the checkpoint") -> None:
    parser.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help=f"load {what} even if it fails verification (no dve_manifest.json, written on "
        "another machine, files changed since it was saved), with a warning. A checkpoint "
        "is code: its pickles run when loaded; pass this only for one from a trusted source",
    )


def verified_checkpoints(paths: list[Path], trust: bool) -> None:
    """Verifies each checkpoint before anything in it is unpickled; warnings if trusted."""
    for path in paths:
        for problem in verify_checkpoint(path, trust=trust):
            print_warning(f"{problem} (loading it anyway: --trust-checkpoint)")


def episodes_parent(default: int) -> argparse.ArgumentParser:
    """``--episodes N``: how many episodes to play."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--episodes",
        type=positive_int,
        default=default,
        metavar="N",
        help="episodes to play (default %(default)s)",
    )
    return parent


def level_set_parent(default: str | None, help: str) -> argparse.ArgumentParser:
    """``--levels {train,test}``: an agent's training levels or the unseen test levels."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--levels", choices=("train", "test"), default=default, help=help)
    return parent


def num_envs_parent(default: int | None = 8, help: str | None = None) -> argparse.ArgumentParser:
    """``--num-envs N``: games played in parallel."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--num-envs",
        type=positive_int,
        default=default,
        metavar="N",
        help=help or "games played in parallel (default %(default)s)",
    )
    return parent


def deterministic_parent() -> argparse.ArgumentParser:
    """``--deterministic``: the most likely action instead of a sampled one."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--deterministic", action="store_true", help="greedy actions instead of sampling"
    )
    return parent


def seed_parent(help: str) -> argparse.ArgumentParser:
    """``--seed N``: the seed of what a command draws at random (default 0)."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--seed", type=non_negative_int, default=0, metavar="N", help=f"{help} (default 0)"
    )
    return parent


def out_dir_parent() -> argparse.ArgumentParser:
    """``--out DIR`` (required): the directory a command writes its files into."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="output directory (created if missing)",
    )
    return parent


def positive_float(text: str) -> float:
    """argparse type: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value
