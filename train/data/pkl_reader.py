"""Read a pickle of plain containers and numeric numpy arrays without any pickle machinery.

AIST++ ships its keypoints as pickles (``keypoints2d/*.pkl``: a dict of numpy arrays). An
``Unpickler`` with a ``find_class`` allow-list still resolves names by import and attribute
lookup, and a dotted name or a prefix rule reaches through it (``numpy.dtypes.X.type.tofile``
wrote files). This module never imports or looks up anything named by the bytes: it walks
the opcode stream itself, accepts only the opcodes such a dict needs and only these exact
(module, name) pairs, compared whole, and builds every value with its own code:

    numpy(.core|._core).multiarray _reconstruct   numpy ndarray   numpy dtype
    numpy(.core|._core).multiarray scalar         numpy(.core|._core).numeric _frombuffer
    _codecs encode   (protocol-2 pickles carry bytes as latin-1 text)

Arrays are numeric only (bool, int, uint, float, complex; no object or structured dtype),
built from bytes present in the stream (nothing is allocated beyond the input's size), and
the stream's length, nesting, memo and item counts are bounded. Anything else is refused
with ``PickleRefused`` (a ``pickle.UnpicklingError``, the type callers already catch).
"""

from __future__ import annotations

import pickle
import struct

import numpy as np

MAX_BYTES = 1 << 30  # a pickle larger than this is refused before it is parsed
MAX_STACK = 100_000  # values on the stack + marks: a bound against hostile nesting
MAX_MEMO = 1_000_000
MAX_OBJECTS = 1_000_000  # values built in all (a memo reference counts as one more)
ARRAY_BYTES_FREE = 1 << 20  # arrays and bytes built: at most twice the pickle's size plus this


class PickleRefused(pickle.UnpicklingError):
    """The bytes are not a pickle of plain containers and numeric numpy arrays."""


class _Global:
    """A whitelisted callable, named by the pickle; called only through ``_reduce``."""

    def __init__(self, name: str):
        self.name = name

    def __repr__(self):
        return self.name


_NDARRAY, _DTYPE, _RECONSTRUCT, _SCALAR, _FROMBUFFER, _ENCODE = (
    _Global(n) for n in ("numpy.ndarray", "numpy.dtype", "_reconstruct", "scalar", "_frombuffer", "_codecs.encode")
)
_GLOBALS = {("numpy", "ndarray"): _NDARRAY, ("numpy", "dtype"): _DTYPE, ("_codecs", "encode"): _ENCODE}
for _core in ("numpy.core", "numpy._core"):  # numpy 1.x pickles say numpy.core, 2.x numpy._core
    _GLOBALS[(f"{_core}.multiarray", "_reconstruct")] = _RECONSTRUCT
    _GLOBALS[(f"{_core}.multiarray", "scalar")] = _SCALAR
    _GLOBALS[(f"{_core}.numeric", "_frombuffer")] = _FROMBUFFER

_NUMERIC_KINDS = "biufc"


class _PendingArray:
    """``_reconstruct(ndarray, (0,), b'b')``: an empty array waiting for its BUILD state
    (BUILD fills ``value`` in place, so memo references made before it see the array)."""

    value = None


class _PendingDtype:
    """``dtype('f4', False, True)``: waiting for its BUILD state (byte order)."""

    def __init__(self, dtype: np.dtype):
        self.dtype = dtype


def _numeric_dtype(code) -> np.dtype:
    if isinstance(code, bytes):
        code = code.decode("latin1")
    if not isinstance(code, str) or not (1 <= len(code) <= 4) or not code.isalnum():
        raise PickleRefused(f"refusing dtype {code!r}: only plain numeric dtypes are read")
    try:
        dt = np.dtype(code)
    except TypeError:
        raise PickleRefused(f"refusing dtype {code!r}: not a numpy dtype code") from None
    if dt.kind not in _NUMERIC_KINDS or dt.names is not None or dt.subdtype is not None:
        raise PickleRefused(f"refusing dtype {code!r}: only numeric dtypes are read")
    return dt


def _as_dtype(obj) -> np.dtype:
    if isinstance(obj, _PendingDtype):
        return obj.dtype
    if isinstance(obj, np.dtype):
        return obj
    raise PickleRefused(f"refusing {type(obj).__name__} where a dtype belongs")


def _shape(obj) -> tuple[int, ...]:
    if isinstance(obj, int) and not isinstance(obj, bool):
        obj = (obj,)
    if (
        not isinstance(obj, tuple)
        or len(obj) > 32
        or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 1 << 40 for n in obj)
    ):
        raise PickleRefused(f"refusing array shape {obj!r}")
    return obj


class _Budget:
    """What one ``loads`` may build: objects, and array bytes bounded by the pickle's own size
    (a memo reference to one bytes value, used as the data of many arrays, would copy it each
    time: 181 bytes of shared references took 6.8 GB)."""

    def __init__(self, n_bytes: int):
        self.objects = 0
        # Twice the input: protocol-2 data is text first (encode), then an array of it.
        self.array_bytes = 2 * n_bytes + ARRAY_BYTES_FREE
        self.limit_bytes = self.array_bytes

    def count(self, k: int = 1) -> None:
        self.objects += k
        if self.objects > MAX_OBJECTS:
            raise PickleRefused(f"pickle builds more than {MAX_OBJECTS} values")

    def take_bytes(self, k: int) -> None:
        self.array_bytes -= k
        if self.array_bytes < 0:
            raise PickleRefused(
                f"pickle's arrays hold more than {self.limit_bytes} bytes: more than its own data (shared references)"
            )


_budget: _Budget | None = None  # set for the duration of one loads() (the reader is not re-entrant)


def _array(data, dtype: np.dtype, shape: tuple[int, ...], fortran: bool) -> np.ndarray:
    """An array from bytes already in the stream: its size must match the declared shape."""
    if isinstance(data, str):  # protocol 2 / Python 2 pickles: bytes as latin-1 text
        data = data.encode("latin1")
    if not isinstance(data, (bytes, bytearray)):
        raise PickleRefused(f"refusing array data of type {type(data).__name__}")
    n = 1
    for d in shape:
        n *= d
    if n * dtype.itemsize != len(data):
        raise PickleRefused(f"array of shape {shape} {dtype} does not match its {len(data)} data bytes")
    if _budget is not None:
        _budget.take_bytes(len(data))
    return np.frombuffer(bytes(data), dtype).reshape(shape, order="F" if fortran else "C").copy()


def _reduce(func, args):
    if not isinstance(func, _Global) or not isinstance(args, tuple):
        raise PickleRefused(f"refusing to call {func!r}")
    if func is _DTYPE:
        # (code, align, copy): bools, or 0 / 1 as Python 2's pickles write them
        if not 1 <= len(args) <= 3 or not all(isinstance(a, (bool, int)) and a in (0, 1) for a in args[1:]):
            raise PickleRefused(f"refusing dtype arguments {args!r}")
        return _PendingDtype(_numeric_dtype(args[0]))
    if func is _RECONSTRUCT:
        if len(args) != 3 or args[0] is not _NDARRAY:
            raise PickleRefused("refusing _reconstruct of anything but numpy.ndarray")
        return _PendingArray()
    if func is _SCALAR:
        if len(args) != 2:
            raise PickleRefused("refusing scalar() arguments")
        dt = _as_dtype(args[0])
        return _array(args[1], dt, (), False)[()]
    if func is _FROMBUFFER:
        if len(args) != 4 or args[3] not in ("C", "F"):
            raise PickleRefused("refusing _frombuffer arguments")
        return _array(args[0], _as_dtype(args[1]), _shape(args[2]), args[3] == "F")
    if func is _ENCODE:
        if len(args) != 2 or not isinstance(args[0], str) or args[1] not in ("latin1", "latin-1"):
            raise PickleRefused("refusing _codecs.encode other than str -> latin1 bytes")
        if _budget is not None:
            _budget.take_bytes(len(args[0]))
        return args[0].encode("latin1")
    raise PickleRefused(f"refusing to call {func!r}")


def _build(obj, state):
    if isinstance(obj, _PendingDtype):
        # (version, byteorder, subarray, names, fields, elsize, alignment, flags)
        if not isinstance(state, tuple) or len(state) < 5 or state[2] is not None or state[3] is not None:
            raise PickleRefused("refusing dtype state: only plain numeric dtypes are read")
        order = state[1]
        if order not in ("<", ">", "|", "="):
            raise PickleRefused(f"refusing dtype byte order {order!r}")
        obj.dtype = obj.dtype if order in ("|", "=") else obj.dtype.newbyteorder(order)
        return obj
    if isinstance(obj, _PendingArray):
        # (version, shape, dtype, is_fortran, data)
        if obj.value is not None or not isinstance(state, tuple) or len(state) not in (4, 5):
            raise PickleRefused("refusing ndarray state")
        shape, dt, fortran, data = state[-4:]
        if not isinstance(fortran, bool):
            raise PickleRefused("refusing ndarray state")
        obj.value = _array(data, _as_dtype(dt), _shape(shape), fortran)
        return obj
    raise PickleRefused(f"refusing BUILD on a {type(obj).__name__}")


def _hashable(key, done: dict | None = None):
    key = _finish(key, done=done)
    if isinstance(key, (str, int, float, bool, bytes)) or key is None:
        return key
    if isinstance(key, tuple) and all(isinstance(k, (str, int, float, bool, bytes)) or k is None for k in key):
        return key
    raise PickleRefused(f"refusing dict key of type {type(key).__name__}")


def _finish(obj, depth: int = 0, done: dict | None = None):
    """A value as it goes into a container or out: built arrays resolved, helpers refused.
    A tuple shared through the memo is finished once and shared again (``done``, by id):
    finishing each reference anew would build 2**n tuples from n doublings."""
    if isinstance(obj, _PendingArray) and obj.value is not None:
        return obj.value
    if isinstance(obj, _PendingDtype):
        return obj.dtype
    if isinstance(obj, (_PendingArray, _Global)):
        raise PickleRefused(f"refusing a bare {obj!r} in the data")
    if isinstance(obj, tuple):
        if depth > 100:
            raise PickleRefused("pickle nests tuples too deeply")
        done = {} if done is None else done
        hit = done.get(id(obj))
        if hit is not None:
            return hit[1]
        if _budget is not None:
            _budget.count(len(obj) + 1)
        out = tuple(_finish(v, depth + 1, done) for v in obj)
        done[id(obj)] = (obj, out)  # the original is kept alive so that its id stays its own
        return out
    return obj


def loads(data: bytes):
    """The object pickled in ``data``: dicts, lists, tuples, str, bytes, numbers, None,
    numeric numpy arrays and scalars. ``PickleRefused`` for anything else."""
    global _budget
    data = bytes(data)
    if len(data) > MAX_BYTES:
        raise PickleRefused(f"refusing a pickle of {len(data)} bytes (at most {MAX_BYTES})")
    _budget = _Budget(len(data))
    try:
        return _parse(data)
    finally:
        _budget = None


def _parse(data: bytes):
    budget = _budget
    finished: dict = {}  # id -> (tuple, its finished copy), shared by every container
    pos, n = 0, len(data)
    stack: list = []
    marks: list[int] = []
    memo: dict[int, object] = {}

    def take(k: int) -> bytes:
        nonlocal pos
        if k < 0 or pos + k > n:
            raise PickleRefused("pickle is truncated")
        out = data[pos : pos + k]
        pos += k
        return out

    def unpack(fmt: str):
        return struct.unpack(fmt, take(struct.calcsize(fmt)))[0]

    def push(v):
        if len(stack) + len(marks) >= MAX_STACK:
            raise PickleRefused("pickle nests too deeply")
        budget.count()
        stack.append(v)

    def pop():
        if not stack or (marks and len(stack) <= marks[-1]):
            raise PickleRefused("pickle stack underflow")
        return stack.pop()

    def pop_mark() -> list:
        if not marks:
            raise PickleRefused("pickle has no MARK where one is needed")
        m = marks.pop()
        items = stack[m:]
        del stack[m:]
        return items

    def top():
        if not stack or (marks and len(stack) <= marks[-1]):
            raise PickleRefused("pickle stack underflow")
        return stack[-1]

    def memo_put(i: int):
        if len(memo) >= MAX_MEMO and i not in memo:
            raise PickleRefused("pickle memo is too large")
        memo[i] = top()

    def memo_get(i: int):
        if i not in memo:
            raise PickleRefused(f"pickle memo has no entry {i}")
        push(memo[i])

    def text(raw: bytes) -> str:
        try:
            return raw.decode("utf-8", "surrogatepass")
        except UnicodeDecodeError:
            raise PickleRefused("pickle holds text that is not UTF-8") from None

    def setitems(d, items):
        if not isinstance(d, dict) or len(items) % 2:
            raise PickleRefused("refusing SETITEMS on something other than a dict")
        for k, v in zip(items[0::2], items[1::2]):
            d[_hashable(k, finished)] = _finish(v, done=finished)

    def appends(lst, items):
        if not isinstance(lst, list):
            raise PickleRefused("refusing APPENDS on something other than a list")
        lst.extend(_finish(v, done=finished) for v in items)

    while True:
        op = take(1)
        if op == b"\x80":  # PROTO
            if not 2 <= take(1)[0] <= 5:
                raise PickleRefused("refusing pickle protocol other than 2-5")
        elif op == b"\x95":  # FRAME (a length hint only)
            take(8)
        elif op == b".":  # STOP
            if len(stack) != 1 or marks:
                raise PickleRefused("pickle ends with a malformed stack")
            return _finish(stack[0], done=finished)
        elif op == b"(":  # MARK
            if len(marks) >= MAX_STACK:
                raise PickleRefused("pickle nests too deeply")
            marks.append(len(stack))
        elif op == b"}":
            push({})  # EMPTY_DICT
        elif op == b"]":
            push([])  # EMPTY_LIST
        elif op == b")":
            push(())  # EMPTY_TUPLE
        elif op == b"d":  # DICT
            d = {}
            setitems(d, pop_mark())
            push(d)
        elif op == b"l":  # LIST
            push([_finish(v, done=finished) for v in pop_mark()])
        elif op == b"t":  # TUPLE
            push(tuple(pop_mark()))
        elif op in (b"\x85", b"\x86", b"\x87"):  # TUPLE1-3
            k = op[0] - 0x84
            items = [pop() for _ in range(k)][::-1]
            push(tuple(items))
        elif op == b"s":  # SETITEM
            v, k = pop(), pop()
            setitems(top(), [k, v])
        elif op == b"u":  # SETITEMS
            items = pop_mark()
            setitems(top(), items)
        elif op == b"a":  # APPEND
            v = pop()
            appends(top(), [v])
        elif op == b"e":  # APPENDS
            items = pop_mark()
            appends(top(), items)
        elif op == b"q":
            memo_put(take(1)[0])  # BINPUT
        elif op == b"r":
            memo_put(unpack("<I"))  # LONG_BINPUT
        elif op == b"\x94":
            memo_put(len(memo))  # MEMOIZE
        elif op == b"h":
            memo_get(take(1)[0])  # BINGET
        elif op == b"j":
            memo_get(unpack("<I"))  # LONG_BINGET
        elif op == b"N":
            push(None)
        elif op == b"\x88":
            push(True)
        elif op == b"\x89":
            push(False)
        elif op == b"J":
            push(unpack("<i"))  # BININT
        elif op == b"K":
            push(take(1)[0])  # BININT1
        elif op == b"M":
            push(unpack("<H"))  # BININT2
        elif op == b"\x8a":  # LONG1 (at most 255 bytes)
            push(int.from_bytes(take(take(1)[0]), "little", signed=True))
        elif op == b"G":
            push(unpack(">d"))  # BINFLOAT
        elif op == b"\x8c":
            push(text(take(take(1)[0])))  # SHORT_BINUNICODE
        elif op == b"X":
            push(text(take(unpack("<I"))))  # BINUNICODE
        elif op == b"\x8d":
            push(text(take(unpack("<Q"))))  # BINUNICODE8
        elif op == b"C":
            push(take(take(1)[0]))  # SHORT_BINBYTES
        elif op == b"B":
            push(take(unpack("<I")))  # BINBYTES
        elif op == b"\x8e":
            push(take(unpack("<Q")))  # BINBYTES8
        elif op == b"\x96":
            push(bytearray(take(unpack("<Q"))))  # BYTEARRAY8
        elif op == b"U":
            push(take(take(1)[0]).decode("latin1"))  # SHORT_BINSTRING (Python 2 str)
        elif op == b"T":
            push(take(unpack("<i")).decode("latin1"))  # BINSTRING
        elif op == b"c":  # GLOBAL 'module\nname\n'
            end1 = data.find(b"\n", pos, pos + 256)
            end2 = data.find(b"\n", end1 + 1, end1 + 257) if end1 >= 0 else -1
            if end2 < 0:
                raise PickleRefused("pickle has a malformed GLOBAL")
            module, name = data[pos:end1].decode("latin1"), data[end1 + 1 : end2].decode("latin1")
            pos = end2 + 1
            push(_lookup(module, name))
        elif op == b"\x93":  # STACK_GLOBAL
            name, module = pop(), pop()
            if not isinstance(module, str) or not isinstance(name, str):
                raise PickleRefused("pickle has a malformed STACK_GLOBAL")
            push(_lookup(module, name))
        elif op == b"R":  # REDUCE
            args, func = pop(), pop()
            push(_reduce(func, args))
        elif op == b"b":  # BUILD
            state = pop()
            obj = pop()
            push(_build(obj, state))
        else:
            raise PickleRefused(f"refusing pickle opcode {op!r} at byte {pos - 1}")


def _lookup(module: str, name: str) -> _Global:
    found = _GLOBALS.get((module, name))  # the whole pair: no prefix, no dotted attribute path
    if found is None:
        raise PickleRefused(f"refusing to unpickle {module}.{name}: only numpy arrays are allowed")
    return found
