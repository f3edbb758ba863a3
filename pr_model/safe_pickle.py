"""Pickles from strangers: load plain containers and numpy arrays, refuse everything else.

HORTO-3DLM ships its labels and ground truth as ``.pkl`` files. ``pickle.load`` on such a file
runs whatever callable the file names, so a crafted file could run ``os.system``. The
:class:`SafeUnpickler` resolves only an allow-list of globals: builtin containers and scalars,
``collections.OrderedDict``, and the few numpy callables that rebuild numeric ndarrays, dtypes
and scalars (under both the numpy 1.x ``numpy.core`` and numpy 2.x ``numpy._core`` paths).
Arrays of dtype ``object`` are refused too: the dataset never needs them, and they are the usual
carrier for arbitrary Python objects inside an array.
"""

from __future__ import annotations

import io
import pickle
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_path
from pr_model.errors import DatasetError

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]

PROTOCOL = 4
"""Pickle protocol written by :func:`safe_dump`: readable by every Python 3 the dataset tools use."""


def _latin1_encode(text: str, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for ``bytes``: latin-1 only.

    Other codecs are data transforms too, but nothing legitimate needs them, so they are refused.
    """
    if encoding.replace("-", "").replace("_", "").lower() not in ("latin1", "iso88591"):
        raise pickle.UnpicklingError(f"refusing _codecs.encode with encoding {encoding!r}")
    return text.encode("latin-1", errors)


_BUILTINS: dict[str, Any] = {
    name: getattr(__import__("builtins"), name)
    for name in (
        "dict", "list", "tuple", "set", "frozenset", "int", "float", "complex",
        "str", "bytes", "bytearray", "bool",
    )
}

_NUMPY: dict[str, Any] = {
    "_reconstruct": _multiarray._reconstruct,
    "scalar": _multiarray.scalar,
}

ALLOWED: dict[tuple[str, str], Any] = {
    **{(mod, name): obj for mod in ("builtins", "__builtin__") for name, obj in _BUILTINS.items()},
    ("collections", "OrderedDict"): OrderedDict,
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    **{(mod, name): obj for mod in ("numpy.core.multiarray", "numpy._core.multiarray") for name, obj in _NUMPY.items()},
    **{(mod, "_frombuffer"): _numeric._frombuffer for mod in ("numpy.core.numeric", "numpy._core.numeric")},
}
"""(module, name) -> the object it resolves to. Names map to objects imported here, so a pickle
naming ``numpy.core`` on numpy 2 never triggers the deprecated module import."""


class SafeUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the globals in :data:`ALLOWED`.

    ``source`` names the file in error messages.
    """

    def __init__(self, file: io.BufferedIOBase, *, source: str | Path = "<bytes>") -> None:
        super().__init__(file)
        self.source = str(source)

    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED[(module, name)]
        except KeyError:
            raise DatasetError(
                f"refusing to unpickle {module}.{name} from {self.source}: "
                "only plain containers and numpy arrays are allowed"
            ) from None


def _refuse_object_arrays(obj: Any, source: str) -> None:
    """Raise DatasetError if an object-dtype ndarray is anywhere inside ``obj``."""
    seen: set[int] = set()
    stack = [obj]
    while stack:
        item = stack.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            if item.dtype.hasobject:
                raise DatasetError(
                    f"refusing to unpickle an object array from {source}: "
                    "only plain containers and numeric numpy arrays are allowed"
                )
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, (list, tuple, set, frozenset)):
            stack.extend(item)


def safe_loads(data: bytes, *, source: str | Path = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; DatasetError on any refusal or corruption."""
    try:
        obj = SafeUnpickler(io.BytesIO(data), source=source).load()
    except DatasetError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, OverflowError, MemoryError) as e:
        raise DatasetError(f"{source}: not a valid pickle ({type(e).__name__}: {e})") from e
    _refuse_object_arrays(obj, str(source))
    return obj


def safe_load(path: str | Path) -> Any:
    """Read and safely unpickle the file at ``path``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror})") from e
    return safe_loads(data, source=path)


def safe_dump(obj: Any, path: str | Path) -> None:
    """Pickle ``obj`` to ``path`` atomically, refusing anything :func:`safe_load` would refuse.

    Checking before writing means a file this project writes can always be read back by it.
    """
    data = pickle.dumps(obj, protocol=PROTOCOL)
    safe_loads(data, source=f"<object for {path}>")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


__all__: list[str] = ["ALLOWED", "SafeUnpickler", "safe_dump", "safe_load", "safe_loads"]
