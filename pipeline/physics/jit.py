"""numba, imported the first time a kernel runs.

Importing numba costs about half a second of interpreter time, and loading a
cached kernel another 0.3 s. A process that only prepares problems, or runs
the sweep kernels compiled ahead of time (``pipeline.compile``), needs
neither. So the physics modules decorate their kernels with ``njit`` and
``intrinsic`` from here instead of numba's: each returns a placeholder that
records the function and numba's options. The first call of any placeholder
(or a look at a dispatcher attribute such as ``signatures``) runs
``materialize``: it imports numba, makes every recorded function what numba's
own decorator would have made (same function, same options, so numba's cache
entries are the same), and puts those in place of the placeholders in every
module of this package. Compiled code only ever sees numba's objects: a
kernel that calls another finds a dispatcher in its module's globals.
Functions decorated after that get numba's objects at once. A placeholder
held outside this package is typed as its numba object by code numba
compiles after ``materialize`` (code compiled by numba's own decorator
before any kernel of this package ran should call ``materialize()`` first).
Kernels of this package are decorated with ``njit`` from here.

numba checks a cached kernel against its own source file only, but a
kernel compiles in the functions of other files it calls (the
joint laws of ``kernel_laws`` inlined into the integrators and the lane
engine): after an edit or a pull that changed only those, numba would load
the old machine code and the engine would compute with the old law. So
``njit`` adds the digest of every source file of the kernel's folder
(``sources_digest``) to the stamp numba's cache index is checked against:
any change of the package's sources recompiles its kernels.
"""
from __future__ import annotations

import hashlib
import sys
import threading
from pathlib import Path

_PACKAGE = __name__.split(".")[0]
_lock = threading.RLock()
_pending: list["Lazy"] = []
_numba = None  # set by materialize


class Lazy:
    """A function decorated for numba before numba is imported: calling it (or
    reading a dispatcher attribute) materializes every placeholder and then
    uses numba's object."""

    __slots__ = ("py_func", "_make", "real", "__weakref__")

    def __init__(self, py_func, make):
        self.py_func = py_func
        self._make = make
        self.real = None

    # what introspection asks first (inspect, functools, reprs) answered without numba
    __name__ = property(lambda self: self.py_func.__name__)
    __wrapped__ = property(lambda self: self.py_func)

    def __call__(self, *args, **kwargs):
        return (self.real or materialize(self))(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") and name.endswith("__"):  # introspection (inspect, copy, pickle): not numba's
            raise AttributeError(name)
        return getattr(self.real or materialize(self), name)

    def __reduce__(self):  # pickled and copied by name, like numba's dispatchers: what the module holds then
        return _by_name, (self.py_func.__module__, self.py_func.__qualname__)

    def __repr__(self):
        return f"<numba placeholder of {self.py_func.__module__}.{self.py_func.__qualname__}>"


def _by_name(module: str, qualname: str):
    import importlib

    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _decorate(make, func):
    digest = digest_of(Path(func.__code__.co_filename).parent)
    with _lock:
        if _numba is not None:
            return make(func, digest)
        lazy = Lazy(func, lambda f: make(f, digest))
        _pending.append(lazy)
        return lazy


def sources_digest(folder: Path) -> str:
    """Digest of every ``*.py`` file of ``folder`` (names and contents)."""
    h = hashlib.sha256()
    for f in sorted(Path(folder).glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


_digests: dict[str, str] = {}  # folder -> sources_digest, taken once per process


def digest_of(folder: Path) -> str:
    """``sources_digest`` of ``folder`` as this process took it, the first time
    it was asked for: for a kernels' folder, when the first of them was
    decorated, i.e. when its modules were imported. A kernel compiled minutes
    later, after a pull changed the files, must not be cached under the new
    files' digest (it runs the code imported before), nor the module compiled
    ahead of time looked up by it (``pipeline.compile``)."""
    key = str(Path(folder).resolve())
    with _lock:
        if key not in _digests:
            _digests[key] = sources_digest(Path(key))
        return _digests[key]


def _stamp_with_sources(dispatcher, digest: str):
    """Add ``digest`` (the sources of the kernel's folder) to the stamp of
    ``dispatcher``'s cache index (module docstring). numba keeps the stamp as
    ``_cache._cache_file._source_stamp``; a numba without it keeps its own."""
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is None or not hasattr(cache_file, "_source_stamp"):
        return dispatcher
    cache_file._source_stamp = (cache_file._source_stamp, digest)
    return dispatcher


def njit(*args, **options):
    """``numba.njit`` (bare, or with options), applied when numba is first needed."""
    def make(f, digest):
        import numba

        return _stamp_with_sources(numba.njit(**options)(f), digest)
    if args and callable(args[0]) and not options:
        return _decorate(make, args[0])
    if args:
        raise TypeError("njit: pass numba's options as keywords")
    return lambda func: _decorate(make, func)


def intrinsic(func):
    """``numba.extending.intrinsic``, applied when numba is first needed."""
    def make(f, digest):
        from numba.extending import intrinsic as numba_intrinsic

        return numba_intrinsic(f)
    return _decorate(make, func)


def materialized() -> bool:
    """numba is imported and the placeholders are replaced."""
    return _numba is not None


def materialize(lazy: Lazy | None = None):
    """Import numba, make numba's object of every placeholder and put it in their
    place in the modules of this package; return ``lazy``'s (thread-safe; once)."""
    global _numba
    with _lock:
        if _numba is None:
            import numba

            for item in _pending:
                item.real = item._make(item.py_func)
            real = {id(item): item.real for item in _pending}
            for name, module in list(sys.modules.items()):
                if name != _PACKAGE and not name.startswith(_PACKAGE + "."):
                    continue
                namespace = getattr(module, "__dict__", None) or {}
                for key, value in list(namespace.items()):
                    if isinstance(value, Lazy):
                        namespace[key] = real[id(value)]
            _pending.clear()
            # a placeholder held elsewhere (a module outside this package that imported a kernel before
            # numba was needed) is typed as numba's object by code numba compiles later
            from numba.extending import typeof_impl

            typeof_impl.register(Lazy)(lambda value, c: numba.typeof(value.real))
            _numba = numba
    return lazy.real if lazy is not None else None
