"""Compiling the kernels: one decorator, a compile cache that cannot go stale, and bound calls.

Every compiled function of the package is made with :func:`kernel` (``numba.njit`` with the
package's flags) and cached on disk by :class:`PackageCache` instead of numba's own cache:

* **Never stale.** numba keys a cached function on its own source file only, so an edit to a
  function it calls in another file would leave the old machine code in use. Here every cached
  function is stamped with a hash of all of the package's compiled modules (every file that
  uses this module; :data:`SOURCE_HASH`) and lives in a directory named after it: any edit to
  any of them recompiles everything on the next import. A compiled function may therefore read
  only globals defined in compiled modules (tests/test_jit.py checks it).
* **Always somewhere to write, or none needed.** The directory is the first writable one of
  ``$NUMBA_CACHE_DIR/particle_gym-<hash>``, ``particle_gym/__pycache__/numba-<hash>``,
  ``$XDG_CACHE_HOME`` (or ``~/.cache``) ``/particle_gym/numba-<hash>`` and a folder in the
  system's temporary directory. If none is writable (a read-only install with no home and no
  writable temporary directory) the kernels are compiled in memory, with one logged warning.
* **A damaged cache is rebuilt, not fatal.** An index or data file that cannot be read (truncated,
  garbled, from an interrupted write) is deleted and the function recompiled, with one logged
  warning naming the file.

Several processes may use the same directory at once: numba writes each file to a temporary
name and renames it into place, and an entry point's compile for one signature is done by one
process at a time (:func:`compile_lock`), so processes that start cold together (a vector env's
worker processes, test workers, the jobs of a cluster) compile it once and load it from the cache
instead of each compiling it.

:func:`bind` looks a compiled specialisation up once for a tuple of arguments (skipping numba's
type dispatch on every call) and, while a cold compile takes longer than
:data:`ANNOUNCE_AFTER` seconds, says so once through the ``particle_gym`` logger.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pathlib
import re
import sys
import tempfile
import threading
import time

try:
    import fcntl
except ImportError:  # not on POSIX: processes do not wait for each other's compiles
    fcntl = None

import numba
import numpy as np
from llvmlite import ir as llvm_ir
from numba.core import sigutils
from numba.core.caching import CompileResultCacheImpl, FunctionCache, _CacheLocator
from numba.core.codegen import JITCodeLibrary
from numba.core.compiler import CompilerBase, DefaultPassBuilder
from numba.core.compiler_machinery import register_pass
from numba.core.registry import CPUDispatcher, cpu_target
from numba.core.runtime import rtsys
from numba.core.typed_passes import NativeLowering
from numba.extending import NativeValue, intrinsic, models, register_model, typeof_impl, unbox

logger = logging.getLogger("particle_gym")

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent.parent
# seconds a compile may run before the one-time notice is logged
ANNOUNCE_AFTER = 1.5


# A compiled function's machine code depends on its own source, on the sources of every
# compiled function it calls and on the module-level constants it reads (numba freezes them).
# All of these live in the package's *compiled modules*: the files that define compiled
# functions with ``kernel``.
_COMPILED = re.compile(rb"^from particle_gym\.physics\.jit import [^\n]*\bkernel\b", re.M)


def compiled_sources(package_dir: pathlib.Path) -> list[pathlib.Path]:
    """The package's compiled modules: this file and every ``.py`` file that imports
    ``kernel`` from it."""
    here = pathlib.Path(__file__).resolve()
    return sorted(p for p in package_dir.rglob("*.py")
                  if p.resolve() == here or _COMPILED.search(p.read_bytes()))


def _source_hash(package_dir: pathlib.Path) -> str:
    """SHA-256 (hex) over the relative path and bytes of every compiled module."""
    sha = hashlib.sha256()
    for path in compiled_sources(package_dir):
        sha.update(str(path.relative_to(package_dir)).encode())
        sha.update(b"\0")
        sha.update(path.read_bytes())
        sha.update(b"\0")
    return sha.hexdigest()


SOURCE_HASH = _source_hash(PACKAGE_DIR)
_TAG = SOURCE_HASH[:16]


def _writable(path: pathlib.Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def _candidate_dirs() -> list[tuple[str, pathlib.Path]]:
    """(description, directory) in order of preference."""
    out = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        out.append(("$NUMBA_CACHE_DIR", pathlib.Path(os.environ["NUMBA_CACHE_DIR"])
                    / f"particle_gym-{_TAG}"))
    out.append(("the package's __pycache__", PACKAGE_DIR / "__pycache__" / f"numba-{_TAG}"))
    home_cache = os.environ.get("XDG_CACHE_HOME") or (
        os.path.join(os.path.expanduser("~"), ".cache") if os.path.expanduser("~") != "~"
        else "")
    if home_cache:
        out.append(("the user cache", pathlib.Path(home_cache) / "particle_gym" / f"numba-{_TAG}"))
    try:
        user = str(os.getuid())
    except AttributeError:  # not on POSIX
        user = "user"
    out.append(("the temporary directory",
                pathlib.Path(tempfile.gettempdir()) / f"particle_gym-{user}-{_TAG}"))
    return out


def _choose_cache_dir() -> pathlib.Path | None:
    """The first writable candidate; None (compile in memory) if there is none."""
    tried = []
    for where, path in _candidate_dirs():
        if _writable(path):
            if tried and where != "the package's __pycache__":
                first_where, first = tried[0]
                if first_where == "$NUMBA_CACHE_DIR" or where == "the temporary directory":
                    logger.warning("particle_gym: cannot write compiled kernels to %s (%s); "
                                   "caching them in %s instead", first, first_where, path)
            return path
        tried.append((where, path))
    logger.warning(
        "particle_gym: no writable directory for the compiled kernels (tried %s); they are "
        "compiled in memory in every process. Set NUMBA_CACHE_DIR to a writable directory to "
        "keep them.", ", ".join(str(p) for _, p in tried))
    return None


CACHE_DIR = _choose_cache_dir()


class _PackageLocator(_CacheLocator):
    """Every function of the package in :data:`CACHE_DIR`, stamped with :data:`SOURCE_HASH`."""

    def __init__(self, py_func):
        self._lineno = py_func.__code__.co_firstlineno
        self._py_file = py_func.__code__.co_filename  # numba names it in a warning

    def ensure_cache_path(self):
        os.makedirs(CACHE_DIR, exist_ok=True)

    def get_cache_path(self):
        return str(CACHE_DIR)

    def get_source_stamp(self):
        # the package's compiled modules, and the function's own file (a task of a user's
        # own, outside the package, is recompiled when its file changes, as numba would)
        try:
            own = hashlib.sha256(pathlib.Path(self._py_file).read_bytes()).hexdigest()
        except OSError:
            own = ""
        return SOURCE_HASH, own

    def get_disambiguator(self):
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func, py_file):
        return cls(py_func)


class _PackageCacheImpl(CompileResultCacheImpl):
    _locator_classes = [_PackageLocator]

    def __init__(self, py_func):
        # as numba's _CacheImpl.__init__, with the package's locator only
        self._lineno = py_func.__code__.co_firstlineno
        self._locator = _PackageLocator(py_func)
        module = os.path.splitext(os.path.basename(py_func.__code__.co_filename))[0]
        self._filename_base = self.get_filename_base(f"{module}.{py_func.__qualname__}",
                                                     getattr(sys, "abiflags", ""))


_warned_damaged = False


class PackageCache(FunctionCache):
    """numba's on-disk cache of one function, in :data:`CACHE_DIR` with the package's stamp;
    an unreadable file is removed and the function recompiled (one warning per process)."""

    _impl_class = _PackageCacheImpl

    def load_overload(self, sig, target_context):
        # numba's FunctionCache.load_overload refreshes the whole target context first, which
        # imports every typing and lowering registry of numba (and, through its BLAS check,
        # scipy): most of a warm process's start-up. Rebuilding a cached function needs only the
        # runtime its machine code links to; a compile refreshes the context itself.
        rtsys.initialize(target_context)
        try:
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)
        except Exception as exc:  # noqa: BLE001 - any unreadable file means: recompile
            self._discard(exc)
            return None

    def save_overload(self, sig, data):
        try:
            super().save_overload(sig, data)
        except OSError as exc:  # a full or vanished disk: keep the compiled code in memory
            logger.warning("particle_gym: could not save a compiled kernel to %s (%s)",
                           self._cache_path, exc)

    def _discard(self, exc: Exception) -> None:
        global _warned_damaged
        index = self._cache_file._index_path
        if not _warned_damaged:
            _warned_damaged = True
            logger.warning("particle_gym: the compile cache file %s could not be read (%s: %s); "
                           "it is removed and the kernels are compiled again", index,
                           type(exc).__name__, exc)
        base = os.path.basename(index).rsplit(".", 1)[0]
        for name in os.listdir(self._cache_path):
            if name.startswith(base):
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(self._cache_path, name))


# --- inner kernels: code that is only ever linked into its callers ---------------------------
#
# numba compiles every function into a library of its own: it optimises the library's module
# (LLVM's module passes) and generates its machine code, and a caller links the callee's module
# into its own and optimises and generates the whole again. A kernel called from compiled code
# only is never run from its own library, so for it both are wasted work, repeated at every level
# of the call tree. Its library here keeps the function-level optimisation (which shrinks the
# code before it is linked) and stops there; the entry point that finally links it optimises and
# generates the whole tree once.


class _LinkOnlyLibrary(JITCodeLibrary):
    """The library of a kernel called from compiled code only: no module passes, no machine
    code; callers link its (function-optimised) module. Cached as bitcode."""

    def _optimize_final_module(self):
        pass  # the caller's module passes optimise this code, inlined where it is called

    def _finalize_final_module(self):
        self._finalize_dynamic_globals()
        self._verify_declare_only_symbols()
        self._finalized = True  # not added to the execution engine: nothing runs from here

    def get_pointer_to_function(self, name):
        self._ensure_finalized()
        return 0  # no machine code (and no Python wrapper: compiled code calls it)

    def serialize_using_object_code(self):
        return self.serialize_using_bitcode()

    @property
    def codegen(self):
        return _EnvlessCodegen(self._codegen)


class _EnvlessCodegen:
    """The codegen of a :class:`_LinkOnlyLibrary` as numba's lowering sees it: its function's
    environment (the Python objects of an object-mode call) is never set, as the function is
    not in the execution engine and, compiled with ``nopython``, touches no Python object."""

    def __init__(self, codegen):
        self._codegen = codegen

    def set_env(self, env_name, env):
        pass

    def __getattr__(self, name):
        return getattr(self._codegen, name)


@register_pass(mutates_CFG=True, analysis_only=False)
class _LinkOnlyLowering(NativeLowering):
    """numba's lowering into a :class:`_LinkOnlyLibrary`."""

    _name = "native_lowering_link_only"

    def run_pass(self, state):
        if state.library is None:
            state.library = _LinkOnlyLibrary(state.targetctx.codegen(),
                                             state.func_id.func_qualname)
            state.library.enable_object_caching()
        return super().run_pass(state)


class _InnerCompiler(CompilerBase):
    """numba's nopython pipeline, lowering into a :class:`_LinkOnlyLibrary`."""

    def define_pipelines(self):
        pm = DefaultPassBuilder.define_nopython_pipeline(self.state)
        pm.passes = [(_LinkOnlyLowering if p is NativeLowering else p, d) for p, d in pm.passes]
        pm.finalize()
        return [pm]


# the options of a kernel called from compiled code only (``@overload`` implementations too):
# no wrappers for calls from Python or through C pointers, and a link-only library
INNER = dict(no_cpython_wrapper=True, no_cfunc_wrapper=True, pipeline_class=_InnerCompiler)


class _InnerDispatcher(CPUDispatcher):
    """A compiled function called from compiled code only (:func:`kernel` without ``entry``):
    numba builds it without the wrappers that let Python call it, so a call from Python is
    refused here instead of jumping into nothing."""

    def __call__(self, *args, **kwargs):
        raise TypeError(f"{self.py_func.__qualname__} is compiled to be called from compiled "
                        "code only (make it with kernel(entry=True) to call it from Python)")


# --- one process compiles an entry point, the others wait and load it -----------------------
#
# Processes that start with a cold cache at once would each compile the same kernels, and where
# they outnumber the cores they also share the cores while doing it: four cold processes on two
# cores each take twice as long as one. An entry point's compile for one signature (which compiles
# the whole call tree below it) is therefore done under an exclusive lock on a file of its own in
# CACHE_DIR: the first process compiles and saves it, the others wait and then load it from the
# cache. The operating system releases the lock of a process that dies (``flock``).

# s a process waits for another process's compile before compiling the kernel itself
COMPILE_LOCK_TIMEOUT = 900.0
# s between two attempts to take a lock another process holds
_LOCK_POLL = 0.05

_held: dict[pathlib.Path, int] = {}  # lock file -> depth, the locks this process holds
_thread_locks: dict[pathlib.Path, threading.RLock] = {}
_thread_locks_guard = threading.Lock()


def _reset_after_fork() -> None:
    # a forked child holds none of its parent's locks (its threads are gone)
    global _thread_locks_guard
    _held.clear()
    _thread_locks.clear()
    _thread_locks_guard = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def _take(fd: int, name: str) -> bool:
    """Take the exclusive lock on ``fd``, waiting up to COMPILE_LOCK_TIMEOUT for a process that
    holds it; False if it could not be had (the caller then compiles without it)."""
    deadline = None
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:  # another process holds it
            pass
        except OSError:  # a file system without locks
            return False
        if deadline is None:
            logger.debug("particle_gym: waiting for another process compiling %s", name)
            deadline = time.monotonic() + COMPILE_LOCK_TIMEOUT
        elif time.monotonic() >= deadline:
            logger.warning("particle_gym: waited %.0f s for another process compiling %s; "
                           "compiling it here as well", COMPILE_LOCK_TIMEOUT, name)
            return False
        time.sleep(_LOCK_POLL)


@contextlib.contextmanager
def compile_lock(name: str):
    """Hold the lock named ``name`` (a file in ``CACHE_DIR/locks``) for the block: exclusive
    between processes, one thread at a time within a process, and re-entrant. Without a cache
    directory, or where the lock file cannot be made or locked, the block runs without it."""
    if CACHE_DIR is None or fcntl is None:
        yield
        return
    path = CACHE_DIR / "locks" / f"{name}.lock"
    with _thread_locks_guard:
        in_process = _thread_locks.setdefault(path, threading.RLock())
    with in_process:
        if _held.get(path):  # this thread holds it already
            _held[path] += 1
            try:
                yield
            finally:
                _held[path] -= 1
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)  # flock needs no write access
        except OSError:
            yield
            return
        try:
            locked = _take(fd, name)
            _held[path] = 1
            try:
                yield
            finally:
                _held[path] = 0
                if locked:
                    fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


class _EntryDispatcher(CPUDispatcher):
    """A compiled function called from Python (:func:`kernel` with ``entry=True``): a signature
    it has not compiled or loaded in this process yet is compiled under :func:`compile_lock`, so
    another process compiling the same one is waited for and its result loaded from the cache."""

    def compile(self, sig):
        args, _ = sigutils.normalize_signature(sig)
        if tuple(args) in self.overloads:
            return super().compile(sig)
        code = self.py_func.__code__
        signature = hashlib.sha256(str(tuple(args)).encode()).hexdigest()[:16]
        module = os.path.splitext(os.path.basename(code.co_filename))[0]
        with compile_lock(f"{module}.{self.py_func.__qualname__}-{code.co_firstlineno}-"
                          f"{signature}"):
            return super().compile(sig)


def kernel(fn=None, *, entry: bool = False, **flags):
    """``numba.njit(**flags)`` with the package's cache (none if :data:`CACHE_DIR` is None).

    ``entry``: the function is called from Python (an entry point, bound with :func:`bind`).
    Any other function is called from compiled code only: it is compiled without numba's
    wrapper for calls from Python (``no_cpython_wrapper``: the wrapper unboxes every array of
    every bundle argument, and generating and optimising it for a function taking a whole model
    cost about as much as the function itself, docs/benchmarks.md, "Start-up") and into a
    link-only library (:data:`INNER`). No function gets the wrapper for calls through a C
    function pointer (``no_cfunc_wrapper``), which nothing here uses. Use as ``@kernel`` or
    ``@kernel(entry=True, ...)``.
    """
    def wrap(f):
        wrappers = dict(no_cfunc_wrapper=True) if entry else INNER
        dispatcher = numba.njit(**flags, **wrappers)(f)
        dispatcher.__class__ = _EntryDispatcher if entry else _InnerDispatcher
        if CACHE_DIR is not None:
            dispatcher._cache = PackageCache(f)
        dispatcher.entry = entry
        dispatcher.kernel_options = flags
        return dispatcher

    return wrap if fn is None else wrap(fn)


# --- bound calls and the one-time compile notice --------------------------------------------

_announced = False
_announce_lock = threading.Lock()


def _announce(what: str) -> None:
    global _announced
    with _announce_lock:
        if _announced:
            return
        _announced = True
    where = f"cached in {CACHE_DIR}" if CACHE_DIR is not None else "not cached (no writable "\
        "directory)"
    logger.warning("particle_gym: compiling the physics kernels for %s; this happens once per "
                   "machine and package version (%s). Run `python -m particle_gym.compile` "
                   "ahead to do it at install time.", what, where)


def suppress_compile_notice() -> None:
    """Never log the compile notice in this process (``python -m particle_gym.compile``)."""
    global _announced
    with _announce_lock:
        _announced = True


@contextlib.contextmanager
def announce_slow_compile(what: str):
    """Log the one-time compile notice if the block runs longer than ANNOUNCE_AFTER seconds."""
    timer = threading.Timer(ANNOUNCE_AFTER, _announce, args=(what,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def bind(dispatcher, args: tuple, literal_args: tuple = (), what: str = "this scene"):
    """The compiled function ``dispatcher`` runs for ``args``, to be called with arguments of
    exactly these types (the same arrays, updated in place, and the same constants); the
    arguments at the indices ``literal_args`` are compiled in as constants (``numba.literally``).

    A numba dispatcher resolves the types of its arguments on every call, which costs about as
    much as a small chain's whole step; ``Dispatcher.compile(signature)`` compiles, or loads from
    the cache, the specialisation for the types of ``args`` and returns its entry point, which
    skips that step (any other return falls back to the dispatcher itself). The entry point checks
    an argument's item size but not its dtype or layout: a caller must keep passing the very
    arrays it bound (updated in place) or bind again when one is replaced.
    """
    if not getattr(dispatcher, "entry", True):
        raise TypeError(f"{dispatcher.py_func.__qualname__} is not an entry point "
                        "(kernel(entry=True)) and cannot be called from Python")
    signature = tuple(numba.types.literal(a) if i in literal_args else numba.typeof(a)
                      for i, a in enumerate(args))
    with announce_slow_compile(what):
        entry = dispatcher.compile(signature)
    return entry if callable(entry) else dispatcher


# --- compile-time choices ----------------------------------------------------------------------

# Flags of the innermost kernels (forces, integrators, walls): no reference counting
# (``_nrt=False``; they allocate nothing and only read and write the arrays they are handed, and
# numba's atomic reference counts of every array unpacked from a bundle cost more than the
# arithmetic of a small chain, see docs/benchmarks.md), and ``error_model="numpy"`` (a float
# division by zero gives inf/nan, which the envs' divergence guard catches, instead of a check on
# every division that keeps the lane loops from being vectorised). A function compiled so must not
# allocate arrays. Entry points that allocate nothing take them too: called from Python, such a
# function unboxes each array argument without allocating a reference-counted record for it.
LANE_FLAGS = dict(_nrt=False, error_model="numpy")


# --- packed arguments: a bundle unboxed once, not at every call --------------------------------
#
# Called from Python, a compiled function unboxes every array of every bundle it is passed (for
# an env step: 64 arrays; docs/benchmarks.md measures what that costs). A bundle
# that is the same arrays at every call can be unboxed once instead: :class:`PackedArgs` stores
# its native form (numba's array structs: data pointer, shape, strides) in memory it owns, and an
# entry point taking a PackedArgs unboxes one address and loads the bundle from there with
# :func:`unpack`.


class PackedArgsType(numba.types.Type):
    """numba's type of a :class:`PackedArgs` whose bundle has type ``args_type``; its native
    value is the address of the stored bundle."""

    def __init__(self, args_type):
        self.args_type = args_type
        super().__init__(name=f"PackedArgs({args_type})")


@register_model(PackedArgsType)
class _PackedArgsModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, llvm_ir.IntType(64))


@unbox(PackedArgsType)
def _unbox_packed_args(typ, obj, c):
    address = c.pyapi.object_getattr_string(obj, "address")
    value = c.pyapi.number_as_ssize_t(address)
    c.pyapi.decref(address)
    return NativeValue(value, is_error=c.pyapi.c_api_error())


@intrinsic
def _store_bundle(typingctx, address, bundle):
    """*(address) <- bundle, in numba's native form of the bundle's type."""
    def codegen(context, builder, signature, args):
        pointer_type = context.get_value_type(signature.args[1]).as_pointer()
        builder.store(args[1], builder.inttoptr(args[0], pointer_type))
        return context.get_dummy_value()

    return numba.types.none(address, bundle), codegen


@intrinsic
def unpack(typingctx, packed):
    """The bundle a :class:`PackedArgs` argument holds (compiled code only)."""
    if not isinstance(packed, PackedArgsType):
        return None
    bundle_type = packed.args_type

    def codegen(context, builder, signature, args):
        pointer_type = context.get_value_type(bundle_type).as_pointer()
        return builder.load(builder.inttoptr(args[0], pointer_type))

    return bundle_type(packed), codegen


@kernel(entry=True, _nrt=False)
def _store(address, bundle):
    _store_bundle(address, bundle)


def _native_words(value, value_type, words: list) -> bool:
    """Append to ``words`` the 64-bit words of numba's native form of ``value`` (numba type
    ``value_type``) and return True, if every leaf of the bundle is an array, a float64 or an
    int64; else return False (the caller falls back to the compiled :func:`_store`).

    These leaves are 8-byte words with no padding between them, nested tuples are their members
    in order, and an array is numba's array struct as its unboxing fills it without reference
    counting (``_nrt=False``): meminfo (null), parent (the array object), nitems, itemsize, data
    pointer, shape[ndim], strides[ndim] (bytes). tests/test_jit.py compares the result with
    the compiled store's, bundle by bundle.
    """
    if isinstance(value_type, numba.types.BaseTuple):
        return all(_native_words(member, member_type, words)
                   for member, member_type in zip(value, value_type.types, strict=True))
    if isinstance(value_type, numba.types.Array):
        words += [0, id(value), value.size, value.itemsize, value.ctypes.data,
                  *value.shape, *value.strides]
        return True
    if value_type == numba.types.float64:
        words.append(int(np.float64(value).view(np.int64)))
        return True
    if value_type == numba.types.int64:
        words.append(int(value))
        return True
    return False


class PackedArgs:
    """A tuple of arrays and constants (a bundle of named tuples) stored once in numba's native
    form, for an entry point to load with :func:`unpack` instead of unboxing every array at every
    call.

    The stored form points into the arrays' memory: it is valid while they live, which this
    object ensures by holding them (``args``), and it sees every in-place update of them; like a
    bound call (:func:`bind`), it is the arrays and constants of the moment it was made, so a
    replaced array or a new constant needs a new PackedArgs. Compiled with ``_nrt=False``, the
    stored arrays carry no reference count of their own.
    """

    def __init__(self, args: tuple):
        self.args = args
        self.args_type = numba.typeof(args)
        context = cpu_target.target_context
        size = context.get_abi_sizeof(context.get_value_type(self.args_type))
        align = 16
        self._memory = np.zeros(size + align, dtype=np.uint8)
        start = -self._memory.ctypes.data % align
        self.address = self._memory.ctypes.data + start
        # written from Python when the bundle's leaves allow it (no compile for a new bundle
        # type), else by the compiled store
        words = []
        if _native_words(args, self.args_type, words) and 8 * len(words) == size:
            self._memory[start:start + size].view(np.int64)[:] = words
        else:
            _store(self.address, args)

    def __reduce__(self):
        raise TypeError("PackedArgs holds memory addresses and does not pickle")


@typeof_impl.register(PackedArgs)
def _typeof_packed_args(value, context):
    return PackedArgsType(value.args_type)
