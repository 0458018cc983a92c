"""The signed manifest of a checkpoint: every file's SHA-256 and an HMAC over them.

:func:`write_manifest` signs a checkpoint with this machine's checkpoint key
(``SignedCheckpointMixin`` in ``signing.py`` calls it after every save);
``loading.py`` checks it before anything is unpickled. Plain Python, no Ray.
Why a checkpoint is signed: docs/cli.md, "Checkpoints are code".
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from pathlib import Path

#: The project's signed list of a checkpoint's files, written beside RLlib's.
MANIFEST_NAME = "dve_manifest.json"
MANIFEST_FORMAT = "dve_rllib checkpoint manifest 1"
#: Overrides where the checkpoint key is (the tests keep one per session).
KEY_PATH_ENV = "DVE_CHECKPOINT_KEY_PATH"


def default_key_path() -> Path:
    """Where this machine's checkpoint key is: $DVE_CHECKPOINT_KEY_PATH, else in ~/.config."""
    override = os.environ.get(KEY_PATH_ENV)
    if override:
        return Path(override).expanduser()
    config_home = os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config"
    return Path(config_home) / "dve_rllib" / "checkpoint_key"


def checkpoint_key(create: bool = False) -> bytes | None:
    """This machine's checkpoint key (32 random bytes as 64 hex digits, a mode-0600 file).

    ``create``: a missing key file is made, atomically (linked into place
    from a private temporary file), so trials saving at the same moment on
    one node agree on one key. Without ``create`` a missing key gives None.
    """
    path = default_key_path()
    if not path.is_file() and create:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
        descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            with os.fdopen(descriptor, "w") as stream:
                stream.write(secrets.token_hex(32) + "\n")
            try:
                os.link(temporary, path)  # fails if another process made it first: use theirs
            except FileExistsError:
                pass
        finally:
            temporary.unlink(missing_ok=True)
    if not path.is_file():
        return None
    key = path.read_text(encoding="utf-8").strip()
    if not key:
        raise ValueError(f"{path}: the checkpoint key file is empty; delete it to make a new one")
    return key.encode("utf-8")


def _sha256(file: Path) -> str:
    digest = hashlib.sha256()
    with file.open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _signed_bytes(files: dict[str, str]) -> bytes:
    """What the HMAC covers: the format and every file's digest, canonically."""
    body = {"format": MANIFEST_FORMAT, "files": dict(sorted(files.items()))}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")


def _all_files(root: Path) -> dict[str, Path]:
    return {
        file.relative_to(root).as_posix(): file
        for file in sorted(root.rglob("*"))
        if file.is_file() and file.name != MANIFEST_NAME
    }


def write_manifest(path: str | os.PathLike[str]) -> Path:
    """Signs the checkpoint at `path`: writes its ``dve_manifest.json``; returns that file.

    The manifest holds the SHA-256 of every file of the checkpoint and an
    HMAC-SHA256 of them with this machine's checkpoint key (made on first
    use). The project's algorithms call it after every save; call it
    yourself only for a checkpoint you trust (one of RLlib's own algorithms
    you trained, say). RLlib ignores the file.
    """
    root = Path(path)
    key = checkpoint_key(create=True)
    files = {name: _sha256(file) for name, file in _all_files(root).items()}
    manifest = {
        "format": MANIFEST_FORMAT,
        "files": dict(sorted(files.items())),
        "hmac_sha256": hmac.new(key, _signed_bytes(files), hashlib.sha256).hexdigest(),
    }
    target = root / MANIFEST_NAME
    temporary = root / f".{MANIFEST_NAME}.tmp"
    temporary.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    os.replace(temporary, target)  # a reader never sees half a manifest
    return target
