"""Checkpoints: the signed manifest, the signing mixin of the algorithms, and reading a checkpoint."""
