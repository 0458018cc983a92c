"""SAVN tensor decoding reads no element outside its storage, for strides of any sign.

Fuzzed: random storage lengths, sizes, strides (negative, zero, positive) and
storage offsets, pickled as torch pickles a tensor and read back through the
codec's safe unpickler. A reference computes every element's storage offset:
the decoder refuses exactly the tensors with an element outside the storage
and decodes the others equal to the reference gather (and to torch's own
``as_strided`` where torch allows the strides: non-negative ones).
"""

from __future__ import annotations

import io
import itertools
from collections import OrderedDict

import numpy as np
import pytest
import torch

from dve_rllib.navigation.backends.offline import savn_codec


class _StridedTensorToPickle:
    """A tensor pickled as torch pickles one (``_rebuild_tensor_v2``), any offset/size/stride."""

    def __init__(self, flat: np.ndarray, offset: int, size: tuple, stride: tuple):
        self.storage = savn_codec._StorageToPickle(flat)
        self.args = (offset, size, stride)

    def __reduce__(self):
        return (savn_codec._rebuild_tensor_v2, (self.storage, *self.args, False, OrderedDict()))


def decoded(flat: np.ndarray, offset: int, size: tuple, stride: tuple) -> np.ndarray:
    buffer = io.BytesIO()
    savn_codec.dump(_StridedTensorToPickle(flat, offset, size, stride), buffer)
    buffer.seek(0)
    tensor = savn_codec.load(buffer, "fuzz.pkl")
    assert isinstance(tensor, savn_codec.PickledTensor)
    return tensor.numpy()


def element_offsets(offset: int, size: tuple, stride: tuple) -> np.ndarray:
    """Every element's storage offset, one index tuple at a time (the reference)."""
    offsets = [
        offset + sum(i * s for i, s in zip(index, stride, strict=True))
        for index in itertools.product(*(range(n) for n in size))
    ]
    return np.array(offsets, dtype=np.int64).reshape(size)


def test_random_sizes_strides_and_offsets_never_read_outside_the_storage() -> None:
    rng = np.random.default_rng(17)
    refused = accepted = negative_accepted = 0
    for _ in range(600):
        numel = int(rng.integers(1, 40))
        flat = rng.standard_normal(numel).astype(np.float32)
        ndim = int(rng.integers(1, 4))
        size = tuple(int(n) for n in rng.integers(0, 5, ndim))
        stride = tuple(int(s) for s in rng.integers(-12, 13, ndim))
        offset = int(rng.integers(0, numel + 8))
        offsets = element_offsets(offset, size, stride)
        inside = offsets.size == 0 or (offsets.min() >= 0 and offsets.max() < numel)
        if not inside:
            with pytest.raises(ValueError, match="outside its storage"):
                decoded(flat, offset, size, stride)
            refused += 1
            continue
        values = decoded(flat, offset, size, stride)
        assert values.shape == size
        np.testing.assert_array_equal(values, flat[offsets] if offsets.size else values)
        if all(s >= 0 for s in stride):  # torch's as_strided takes no negative stride
            expected = torch.as_strided(torch.from_numpy(flat), size, stride, offset)
            np.testing.assert_array_equal(values, expected.numpy())
        accepted += 1
        negative_accepted += any(s < 0 for s, n in zip(stride, size, strict=True) if n > 1)
    # The fuzz covers both outcomes, and valid tensors with a stride going backwards.
    assert refused > 100 and accepted > 100 and negative_accepted > 10


@pytest.mark.parametrize(
    "offset, size, stride",
    [
        (0, (2, 2), (2, -1)),  # element [0, 1] is at offset -1
        (3, (2, 3), (-3, 1)),  # row 1 is offsets 0..2, but row 0 ends at offset 5 of 0..4
        (1, (3,), (-1,)),  # [2] at -1
        (0, (2,), (1 << 40,)),  # far past the end (a segfault before the check)
        (2, (2, 2), (-(1 << 40), 1)),  # far below the start
        (-1, (1,), (1,)),  # a negative storage offset (Python's slice would wrap)
    ],
)
def test_mixed_sign_strides_reaching_outside_are_refused(offset, size, stride) -> None:
    flat = np.arange(5, dtype=np.float32)
    with pytest.raises(ValueError, match="pickled tensor"):
        decoded(flat, offset, size, stride)


def test_backwards_and_unused_strides_decode_what_they_address() -> None:
    flat = np.arange(6, dtype=np.float32)
    # Rows backwards from the last: [[3, 4, 5], [0, 1, 2]].
    np.testing.assert_array_equal(
        decoded(flat, 3, (2, 3), (-3, 1)), np.array([[3, 4, 5], [0, 1, 2]], np.float32)
    )
    # A dimension of one element never moves, whatever its stride.
    np.testing.assert_array_equal(decoded(flat, 2, (1, 2), (1 << 50, 1)), [[2, 3]])
    assert decoded(flat, 99, (0, 3), (-7, 1)).shape == (0, 3)  # no element: nothing read
