"""SignedCheckpointMixin: an RLlib ``Algorithm`` whose every save is signed (``manifest.py``)."""

from __future__ import annotations

import logging

from dve_rllib.checkpoint.manifest import write_manifest

logger = logging.getLogger(__name__)


class SignedCheckpointMixin:
    """Writes the signed manifest after RLlib's ``save_to_path`` (Tune's saves come here too).

    Goes in front of an RLlib ``Algorithm`` (``DVEPPO``, ``DVEIMPALA``). A
    checkpoint written straight to a remote filesystem (a URI) is not signed:
    Tune writes locally first.
    """

    def save_to_path(self, path=None, *, state=None, filesystem=None, use_msgpack=False) -> str:
        written = super().save_to_path(
            path, state=state, filesystem=filesystem, use_msgpack=use_msgpack
        )
        if _is_local(written, filesystem):
            write_manifest(written)
        else:
            logger.warning("%s: a checkpoint on a remote filesystem is not signed", written)
        return written


def _is_local(path: str, filesystem) -> bool:
    if filesystem is not None:
        import pyarrow.fs  # heavy and optional: only where a filesystem is given

        return isinstance(filesystem, pyarrow.fs.LocalFileSystem)
    return "://" not in str(path)
