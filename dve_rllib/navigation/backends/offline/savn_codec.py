"""SAVN's episode pickles without SAVN or torch: safe loading, tensor decoding and writing.

``SafeUnpickler`` maps SAVN's ``ThorAgentState`` and torch's tensor rebuild
functions to local stand-ins and refuses every other class; ``dump`` writes
files with SAVN's and torch's class paths.
"""

from __future__ import annotations

import builtins
import contextlib
import io
import os
import pickle
import struct
import sys
import types
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any, BinaryIO

import numpy as np

from dve_rllib.navigation.lattice import AgentState, parse_key, state_key

SAVN_STATE_MODULE = "datasets.offline_controller_with_small_rotation"
SAVN_STATE_CLASS = "ThorAgentState"
# SAVN's files use pickle protocol 3; so do the files written here.
PICKLE_PROTOCOL = 3


# --------------------------------------------------------------------------- reading


class ThorAgentState:
    """Stand-in for SAVN's ``ThorAgentState``: position, heading and horizon of an agent.

    Unpickled episode files get this class in place of SAVN's; it keeps
    SAVN's attributes (x, y, z, rotation, horizon), its rounding and its
    string form (the state key).
    """

    def __init__(self, x: float, y: float, z: float, rotation: float, horizon: float):
        self.x = round(x, 2)
        self.y = y
        self.z = round(z, 2)
        self.rotation = round(rotation)
        self.horizon = round(horizon)

    def key(self) -> str:
        return state_key(self.x, self.z, self.rotation, self.horizon)

    def agent_state(self) -> AgentState:
        return parse_key(self.key())

    def __str__(self) -> str:
        return self.key()

    def __repr__(self) -> str:
        return (
            f"ThorAgentState(x={self.x!r}, y={self.y!r}, z={self.z!r}, "
            f"rotation={self.rotation!r}, horizon={self.horizon!r})"
        )

    def __eq__(self, other: object) -> bool:
        # SAVN's equality: y is ignored.
        if isinstance(other, ThorAgentState):
            return (self.x, self.z, self.rotation, self.horizon) == (
                other.x,
                other.z,
                other.rotation,
                other.horizon,
            )
        return NotImplemented

    __hash__ = None  # as SAVN's class (it defines __eq__ only)


class PickledStorage:
    """The bytes of a pickled torch storage (``torch.storage._load_from_bytes``), not decoded."""

    def __init__(self, data: bytes):
        if not isinstance(data, bytes | bytearray):
            raise pickle.UnpicklingError("torch storage: expected bytes")
        self.data = bytes(data)


class PickledTensor:
    """A pickled torch tensor (``torch._utils._rebuild_tensor_v2``), decoded on demand."""

    def __init__(self, storage, storage_offset, size, stride, *_rest):
        if not isinstance(storage, PickledStorage):
            raise pickle.UnpicklingError("torch tensor: expected a pickled storage")
        self.storage = storage
        self.storage_offset = int(storage_offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)

    def numpy(self) -> np.ndarray:
        """The tensor as a float32 array (decoded here, without torch).

        ValueError unless every element's storage offset lies in the storage,
        for strides of any sign (a negative one reaches below the tensor's
        storage_offset): the view is made from raw pointers, and one element
        out of bounds would read the heap.
        """
        flat = decode_torch_storage(self.storage.data)
        if min(self.size, default=0) < 0 or self.storage_offset < 0:
            raise ValueError(
                f"pickled tensor: size {self.size} and storage offset {self.storage_offset} "
                "must be >= 0"
            )
        if len(self.stride) != len(self.size):
            raise ValueError(
                f"pickled tensor: {len(self.size)} sizes but {len(self.stride)} strides"
            )
        if 0 in self.size:
            return np.zeros(self.size, np.float32)  # no element: nothing is read
        # Along a dimension of n elements, stride s reaches offsets 0..(n-1)*s
        # from the start, below it when s < 0: the lowest and the highest offset
        # of any element are these sums.
        reach = [(n - 1) * s for n, s in zip(self.size, self.stride, strict=True)]
        lowest = self.storage_offset + sum(min(0, r) for r in reach)
        highest = self.storage_offset + sum(max(0, r) for r in reach)
        if lowest < 0 or highest >= flat.size:
            raise ValueError(
                f"pickled tensor: size {self.size}, stride {self.stride} and storage offset "
                f"{self.storage_offset} reach elements {lowest}..{highest}, outside its storage "
                f"of {flat.size}"
            )
        view = np.lib.stride_tricks.as_strided(
            flat[self.storage_offset :],
            self.size,
            # A dimension of one element never moves: its stride (any integer) is not used.
            tuple(
                s * flat.itemsize if n > 1 else 0
                for n, s in zip(self.size, self.stride, strict=True)
            ),
            writeable=False,
        )
        return view.astype(np.float32, copy=True)


# torch's legacy serialization (torch.save(..., _use_new_zipfile_serialization=False)),
# which pickled tensors carry as bytes: 3 header pickles, the storage's persistent
# id, the list of storage keys, then per storage its element count (int64) and data.
_TORCH_MAGIC = 0x1950A86A20F9469CFC6C
_TORCH_PROTOCOL = 1001
_STORAGE_DTYPES = {
    "FloatStorage": "<f4",
    "DoubleStorage": "<f8",
    "HalfStorage": "<f2",
    "LongStorage": "<i8",
    "IntStorage": "<i4",
    "ShortStorage": "<i2",
    "CharStorage": "i1",
    "ByteStorage": "u1",
    "BoolStorage": "?",
}


class _NoGlobalsUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        raise pickle.UnpicklingError(f"torch storage: refuses to load {module}.{name}")


class _StorageIdUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module == "torch" and name in _STORAGE_DTYPES:
            return np.dtype(_STORAGE_DTYPES[name])
        raise pickle.UnpicklingError(f"torch storage: refuses to load {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"torch storage: unexpected persistent id {pid!r}")
        _, dtype, key, _location, numel = pid[:5]
        return dtype, str(key), int(numel)


def decode_torch_storage(blob: bytes) -> np.ndarray:
    """The flat data of a storage pickled by torch (its legacy format), as a numpy array."""
    f = io.BytesIO(blob)
    try:
        magic = _NoGlobalsUnpickler(f).load()
        protocol = _NoGlobalsUnpickler(f).load()
        _NoGlobalsUnpickler(f).load()  # sys info: endianness and type sizes
        if magic != _TORCH_MAGIC or protocol != _TORCH_PROTOCOL:
            raise ValueError("torch storage: not torch's legacy format")
        dtype, key, numel = _StorageIdUnpickler(f).load()
        keys = _NoGlobalsUnpickler(f).load()
        arrays = {}
        for stored_key in keys:
            (count,) = struct.unpack("<q", f.read(8))
            data = f.read(count * dtype.itemsize)
            if len(data) != count * dtype.itemsize:
                raise ValueError("torch storage: truncated data")
            arrays[str(stored_key)] = np.frombuffer(data, dtype).copy()
        return arrays[key][:numel]
    except (EOFError, KeyError, TypeError, struct.error) as error:
        raise ValueError(f"torch storage: not torch's legacy format ({error!r})") from None


def _binunicode(text: str) -> bytes:
    data = text.encode("utf-8")
    return b"X" + struct.pack("<I", len(data)) + data


def encode_torch_storage(array: np.ndarray) -> bytes:
    """A float32 array as torch pickles a FloatStorage (its legacy format, as in SAVN's files)."""
    flat = np.ascontiguousarray(array, dtype="<f4").reshape(-1)
    key = "0"
    sys_info = {
        "protocol_version": _TORCH_PROTOCOL,
        "little_endian": True,
        "type_sizes": {"short": 2, "int": 4, "long": 4},
    }
    # The persistent id ('storage', torch.FloatStorage, key, 'cpu', numel, None),
    # written opcode by opcode: pickle would import torch to name the class.
    storage_id = (
        b"\x80\x02("
        + _binunicode("storage")
        + b"ctorch\nFloatStorage\n"
        + _binunicode(key)
        + _binunicode("cpu")
        + b"J"
        + struct.pack("<i", flat.size)
        + b"NtQ."
    )
    return b"".join(
        [
            pickle.dumps(_TORCH_MAGIC, protocol=2),
            pickle.dumps(_TORCH_PROTOCOL, protocol=2),
            pickle.dumps(sys_info, protocol=2),
            storage_id,
            pickle.dumps([key], protocol=2),
            struct.pack("<q", flat.size),
            flat.tobytes(),
        ]
    )


# Safe builtins a pickled list of dicts may name (protocol 3 names sets this way).
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("builtins", name): getattr(builtins, name)
    for name in (
        "set",
        "frozenset",
        "list",
        "dict",
        "tuple",
        "int",
        "float",
        "str",
        "bytes",
        "bool",
    )
}
_SAFE_GLOBALS[("collections", "OrderedDict")] = OrderedDict
_SAFE_GLOBALS[(SAVN_STATE_MODULE, SAVN_STATE_CLASS)] = ThorAgentState
_SAFE_GLOBALS[("torch._utils", "_rebuild_tensor_v2")] = PickledTensor
_SAFE_GLOBALS[("torch.storage", "_load_from_bytes")] = PickledStorage


class SafeUnpickler(pickle.Unpickler):
    """Loads SAVN's episode files: SAVN's ThorAgentState and torch tensors map to stand-ins.

    Any other class or function (anything but a few builtin containers) is
    refused, so a file cannot run code when it is loaded.
    """

    def __init__(self, file, path: str | os.PathLike = "<pickle>"):
        super().__init__(file)
        self.path = str(path)

    def find_class(self, module: str, name: str):
        found = _SAFE_GLOBALS.get((module, name))
        if found is None:
            raise pickle.UnpicklingError(
                f"{self.path!r}: refuses to load {module}.{name}: SAVN's episode files may "
                f"hold only {SAVN_STATE_MODULE}.{SAVN_STATE_CLASS}, torch tensors and builtin "
                "containers"
            )
        return found


def load(file: BinaryIO, path: str | os.PathLike = "<pickle>") -> Any:
    """Unpickle one of SAVN's episode files with :class:`SafeUnpickler`."""
    return SafeUnpickler(file, path).load()


# --------------------------------------------------------------------------- writing

# SAVN's class path for pickles we write: a subclass named and placed like SAVN's.
_SavnThorAgentState = type(
    SAVN_STATE_CLASS,
    (ThorAgentState,),
    {"__module__": SAVN_STATE_MODULE, "__qualname__": SAVN_STATE_CLASS, "__hash__": None},
)


def _load_from_bytes(data):  # named torch.storage._load_from_bytes in the pickle
    raise RuntimeError("stand-in, never called")


def _rebuild_tensor_v2(*args):  # named torch._utils._rebuild_tensor_v2 in the pickle
    raise RuntimeError("stand-in, never called")


class _StorageToPickle:
    def __init__(self, array: np.ndarray):
        self.blob = encode_torch_storage(array)

    def __reduce__(self):
        return (_load_from_bytes, (self.blob,))


class _TensorToPickle:
    """Pickles as torch pickles a 1-d float tensor, without importing torch."""

    def __init__(self, array: np.ndarray):
        flat = np.asarray(array, dtype=np.float32).reshape(-1)
        self.storage = _StorageToPickle(flat)
        self.size = (flat.size,)

    def __reduce__(self):
        return (_rebuild_tensor_v2, (self.storage, 0, self.size, (1,), False, OrderedDict()))


@contextlib.contextmanager
def _savn_pickle_names() -> Iterator[None]:
    """Make the class paths of SAVN's pickles importable for pickle while writing, then undo it.

    pickle records a class or function by module and name and checks that
    the name imports back to the same object; stand-in modules (SAVN's
    ``datasets.offline_controller_with_small_rotation``, torch's ``_utils``
    and ``storage``) go into sys.modules for the duration of the dump only,
    and whatever was there is restored.
    """
    stand_ins = {
        SAVN_STATE_MODULE: {SAVN_STATE_CLASS: _SavnThorAgentState},
        "torch._utils": {"_rebuild_tensor_v2": _rebuild_tensor_v2},
        "torch.storage": {"_load_from_bytes": _load_from_bytes},
    }
    missing = object()
    names = ("datasets", "torch", *stand_ins)
    saved = {name: sys.modules.get(name, missing) for name in names}
    for package in ("datasets", "torch"):
        if package not in sys.modules:
            module = types.ModuleType(package)
            module.__path__ = []
            sys.modules[package] = module
    for name, attributes in stand_ins.items():
        module = types.ModuleType(name)
        for attribute, value in attributes.items():
            value.__module__ = name
            value.__qualname__ = attribute
            setattr(module, attribute, value)
        sys.modules[name] = module
    try:
        yield
    finally:
        for name, previous in saved.items():
            if previous is missing:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = previous


def _as_savn_state(state: ThorAgentState | AgentState | str, y: float) -> ThorAgentState:
    if isinstance(state, str):
        state = parse_key(state)
    if isinstance(state, AgentState):
        return _SavnThorAgentState(state.x, y, state.z, state.rotation, state.horizon)
    out = _SavnThorAgentState.__new__(_SavnThorAgentState)
    out.__dict__.update(vars(state))
    return out


def savn_state(state: ThorAgentState | AgentState | str, y: float) -> ThorAgentState:
    """A state that pickles under SAVN's class path (from a key or an AgentState: at height y)."""
    return _as_savn_state(state, y)


def pickled_tensor(array: np.ndarray) -> Any:
    """A 1-d float array that pickles as torch pickles a FloatTensor (torch not needed)."""
    return _TensorToPickle(array)


def dump(obj: Any, file: BinaryIO) -> None:
    """Pickle ``obj`` as SAVN's files are (protocol 3, SAVN's and torch's class paths)."""
    with _savn_pickle_names():
        pickle.dump(obj, file, protocol=PICKLE_PROTOCOL)
