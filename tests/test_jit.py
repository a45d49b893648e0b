"""The compile cache (physics/jit.py): never stale, always somewhere to write or none needed,
rebuilt when damaged, shared by concurrent processes; and what compiled code may read.

The cache tests run the package in fresh processes, from a copy of it when they edit it.
"""

from __future__ import annotations

import ast
import importlib
import os
import shutil
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numba
import pytest

import particle_gym
from particle_gym.physics import jit

PACKAGE = Path(particle_gym.__file__).resolve().parent

# a small computation through a cached entry point whose result depends on forces.py
PROBE = textwrap.dedent("""
    import logging, sys
    logging.basicConfig(level=logging.WARNING, format="LOG %(message)s")
    from particle_gym.physics import ModelBuilder, ParticleSystem
    from particle_gym.physics import jit
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 1.0], mass=2.0)
    b.add_gravity([0.0, -9.81])
    system = ParticleSystem(b.finalize())
    system.step(0.1, 1)
    print("RESULT", repr(float(system.v[0, 0, 1])), "CACHE", jit.CACHE_DIR)
    from particle_gym.physics import lanes
    print("COMPILED", sum(lanes.advance_batch._cache_misses.values()))
""")


def run_probe(cwd: Path, env: dict, code: str = PROBE) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def result(out) -> float:
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT")][-1]
    return float(line.split()[1])


@pytest.fixture
def package_copy(tmp_path):
    """A copy of the package's sources under tmp_path (importable from there), and an
    environment whose numba cache is empty and private."""
    shutil.copytree(PACKAGE, tmp_path / "particle_gym",
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, PYTHONPATH=str(tmp_path), NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    return tmp_path, env


@pytest.mark.slow
def test_an_edit_to_another_compiled_module_recompiles(package_copy):
    # the cached entry point is in lanes.py; the edit is in forces.py, which it calls: numba's
    # own cache (keyed on lanes.py alone) would keep running the old gravity
    root, env = package_copy
    first = run_probe(root, env)
    assert result(first) == pytest.approx(-0.981, rel=1e-12)
    assert str(root / "cache") in first.stdout
    again = run_probe(root, env)
    assert result(again) == result(first)
    forces = root / "particle_gym" / "physics" / "forces.py"
    source = forces.read_text()
    edited = source.replace("weight = mass[i] * gravity.acceleration[g, k]",
                            "weight = 2.0 * mass[i] * gravity.acceleration[g, k]")
    assert edited != source
    forces.write_text(edited)
    after = run_probe(root, env)
    assert result(after) == pytest.approx(-1.962, rel=1e-12)


@pytest.mark.slow
def test_a_damaged_cache_is_rebuilt_with_one_warning(package_copy):
    root, env = package_copy
    good = result(run_probe(root, env))
    files = list((root / "cache").rglob("*.nb*"))
    assert any(f.suffix == ".nbi" for f in files) and any(f.suffix == ".nbc" for f in files)
    for i, f in enumerate(sorted(files)):
        data = f.read_bytes()
        # truncate some, garble the others
        f.write_bytes(data[: len(data) // 3] if i % 2 else b"not a pickle" + data[:7])
    damaged = run_probe(root, env)
    assert result(damaged) == good
    warnings = [x for x in damaged.stderr.splitlines() if "could not be read" in x]
    assert len(warnings) == 1, damaged.stderr
    # and the rebuilt cache is used quietly next time
    clean = run_probe(root, env)
    assert result(clean) == good and "could not be read" not in clean.stderr


@pytest.mark.slow
def test_an_unwritable_cache_location_falls_back(package_copy):
    # NUMBA_CACHE_DIR, the package's __pycache__ and the user cache cannot be created (a file
    # stands in the way of each): the temporary directory takes the cache, with a warning
    root, env = package_copy
    blocker = root / "blocker"
    blocker.write_text("a file, not a directory")
    (root / "particle_gym" / "__pycache__").write_text("a file, not a directory")
    env = {k: v for k, v in env.items() if k not in ("HOME", "XDG_CACHE_HOME")}
    env.update(NUMBA_CACHE_DIR=str(blocker / "cache"), XDG_CACHE_HOME=str(blocker / "home"),
               TMPDIR=str(root / "tmp"))
    (root / "tmp").mkdir()
    out = run_probe(root, env)
    assert result(out) == pytest.approx(-0.981, rel=1e-12)
    assert str(root / "tmp") in out.stdout.split("CACHE")[1]
    assert any("cannot write compiled kernels" in x for x in out.stderr.splitlines()), out.stderr


@pytest.mark.slow
def test_no_writable_location_compiles_in_memory(package_copy):
    # nothing is writable: simulated by making every candidate directory unwritable from the
    # inside (the test runs as any user, root included)
    root, env = package_copy
    code = textwrap.dedent("""
        import pathlib, sys, tempfile
        # every directory the cache could use is a path under a file
        blocker = pathlib.Path(sys.argv[1])
        tempfile.gettempdir = lambda: str(blocker / "tmp")
        """) + PROBE
    blocker = root / "blocker"
    blocker.write_text("x")
    (root / "particle_gym" / "__pycache__").write_text("x")
    env = {k: v for k, v in env.items() if k not in ("HOME", "XDG_CACHE_HOME")}
    env.update(NUMBA_CACHE_DIR=str(blocker / "cache"), XDG_CACHE_HOME=str(blocker / "home"))
    out = subprocess.run([sys.executable, "-c", code, str(blocker)], cwd=root, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert result(out) == pytest.approx(-0.981, rel=1e-12)
    assert "CACHE None" in out.stdout
    assert any("compiled in memory" in x for x in out.stderr.splitlines()), out.stderr


@pytest.mark.slow
def test_four_cold_processes_compile_into_one_cache_at_once(package_copy):
    root, env = package_copy
    procs = [subprocess.Popen([sys.executable, "-c", PROBE], cwd=root, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(4)]
    outs = [p.communicate(timeout=900) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    values = {float([x for x in o[0].splitlines() if x.startswith("RESULT")][0].split()[1])
              for o in outs}
    assert len(values) == 1 and values.pop() == pytest.approx(-0.981, rel=1e-12)
    # one of them compiled the step; the others waited for it and loaded it from the cache
    compiled = [int(x.split()[1]) for o in outs for x in o[0].splitlines()
                if x.startswith("COMPILED")]
    assert sorted(compiled) == [0, 0, 0, 1], outs
    # the cache they wrote together loads
    assert result(run_probe(root, env)) == pytest.approx(-0.981, rel=1e-12)


# a process that takes the compile lock "probe", with a short wait, and says whether it waited
LOCK_TAKER = textwrap.dedent("""
    import logging, time
    logging.basicConfig(level=logging.DEBUG, format="LOG %(message)s")
    logging.getLogger("numba").setLevel(logging.WARNING)
    from particle_gym.physics import jit
    jit.COMPILE_LOCK_TIMEOUT = 1.0
    start = time.monotonic()
    with jit.compile_lock("probe"):
        print("TOOK", round(time.monotonic() - start, 2))
""")


@pytest.mark.skipif(jit.CACHE_DIR is None or getattr(jit, "fcntl", None) is None,
                    reason="no cache directory or no file locks here")
def test_the_compile_lock_excludes_other_processes_and_is_reentrant():
    with jit.compile_lock("probe"):
        with jit.compile_lock("probe"):  # re-entrant: a nested hold does not wait for itself
            held = subprocess.run([sys.executable, "-c", LOCK_TAKER], capture_output=True,
                                  text=True, timeout=120)
    assert held.returncode == 0, held.stderr[-2000:]
    # the other process waited, gave up after its timeout and went on, saying so
    assert "waiting for another process compiling probe" in held.stderr
    assert "compiling it here as well" in held.stderr
    assert float(held.stdout.split("TOOK")[1]) >= 1.0
    free = subprocess.run([sys.executable, "-c", LOCK_TAKER], capture_output=True, text=True,
                          timeout=120)
    assert free.returncode == 0, free.stderr[-2000:]
    assert "waiting" not in free.stderr and float(free.stdout.split("TOOK")[1]) < 1.0


# --- what compiled code may read --------------------------------------------------------------


def _compiled_module_names() -> list[str]:
    return [".".join(("particle_gym", *p.relative_to(PACKAGE).with_suffix("").parts))
            for p in jit.compiled_sources(PACKAGE)]


def _kernels(module) -> list:
    out = []
    for value in vars(module).values():
        if isinstance(value, numba.core.registry.CPUDispatcher) and (
                value.py_func.__module__ == module.__name__):
            out.append(value.py_func)
        kernel = getattr(value, "kernel", None)  # jit.optional wrappers
        if isinstance(kernel, numba.core.registry.CPUDispatcher):
            out.append(kernel.py_func)
    return out


def _global_names(fn) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(textwrap.dedent(inspect_source(fn)))):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
            names.add(node.id)
    return names - set(fn.__code__.co_varnames) - set(dir(__builtins__))


def inspect_source(fn) -> str:
    import inspect

    return inspect.getsource(fn)


def test_compiled_code_reads_globals_from_compiled_modules_only():
    """numba freezes the globals a compiled function reads; the cache stamp covers the compiled
    modules only, so a constant from any other module would go stale in the cache."""
    compiled = set(_compiled_module_names())
    assert {"particle_gym.physics.forces", "particle_gym.envs.step",
            "particle_gym.tasks.reach"} <= compiled
    checked = 0
    for name in sorted(compiled):
        module = importlib.import_module(name)
        for fn in _kernels(module):
            for g in _global_names(fn):
                value = fn.__globals__.get(g)
                if value is None or isinstance(value, (types.ModuleType, type)):
                    continue  # numpy, math, numba, classes such as a NamedTuple bundle
                origin = getattr(value, "__module__", None) or getattr(
                    getattr(value, "py_func", None), "__module__", None)
                if origin is not None and not origin.startswith("particle_gym"):
                    continue  # a numpy/numba function
                if origin is not None:
                    assert origin in compiled, f"{fn.__qualname__} reads {g} from {origin}"
                else:  # a constant: it must be assigned in a compiled module
                    assert any(g in vars(importlib.import_module(m)) and _assigned_in(m, g)
                               for m in compiled), f"{fn.__qualname__} reads constant {g}"
                checked += 1
    assert checked > 50


def _assigned_in(module_name: str, name: str) -> bool:
    path = Path(importlib.import_module(module_name).__file__)
    tree = ast.parse(path.read_text())
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else (
            [node.target] if isinstance(node, ast.AnnAssign) else [])
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return True
    return False


def test_a_kernel_that_is_not_an_entry_point_refuses_calls_from_python():
    """Compiled without numba's Python wrapper, such a function would jump into nothing if
    called from Python: the call and a bind are refused with a TypeError instead."""
    import numpy as np

    from particle_gym.physics.lanes import finite_and_slower_than

    x = np.zeros((2, 2))
    with pytest.raises(TypeError, match="compiled code only"):
        finite_and_slower_than(x, x, 1.0)
    with pytest.raises(TypeError, match="not an entry point"):
        jit.bind(finite_and_slower_than, (x, x, 1.0))
    assert numba.njit(lambda x: finite_and_slower_than(x, x, 1.0))(x)  # from compiled code


# --- inner kernels: link-only libraries -------------------------------------------------------


def test_an_inner_kernel_has_no_machine_code_of_its_own_and_its_callers_run_it():
    """With the options of every inner kernel (``jit.INNER``; no disk cache here, so the
    compile happens in this test) the library is link-only: not in numba's execution engine,
    so its code runs only where a caller linked and compiled it."""

    def affine(x, scale):
        return scale * x + 1.0

    inner = numba.njit(**jit.INNER)(affine)
    caller = numba.njit(lambda x: inner(x, 3.0))
    assert caller(2.0) == 7.0
    (compiled_inner,) = inner.overloads.values()
    (compiled_caller,) = caller.overloads.values()
    assert type(compiled_inner.library) is jit._LinkOnlyLibrary
    engine = compiled_inner.library._codegen._engine
    assert not engine.is_symbol_defined(compiled_inner.fndesc.mangled_name)
    assert engine.is_symbol_defined(compiled_caller.fndesc.llvm_cpython_wrapper_name)


# one integrator's step, then another's in a later process: the second compiles its entry points
# from the inner kernels the first cached (accelerations, settle_contacts, ...), loaded as bitcode
STEP_PROBE = textwrap.dedent("""
    import sys
    from particle_gym.physics import ModelBuilder, ParticleSystem
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 1.0], mass=2.0)
    b.add_particle([0.3, 1.2], mass=1.0)
    b.add_gravity([0.0, -9.81])
    b.add_spring(0, 1, stiffness=50.0, damping=0.5)
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=0.5)
    system = ParticleSystem(b.finalize(), integrator=sys.argv[1])
    system.step(0.01, 150)
    print("RESULT", system.x.tobytes().hex(), system.v.tobytes().hex())
""")


@pytest.mark.slow
def test_entry_points_built_from_cached_inner_kernels_give_the_same_bits(package_copy):
    root, env = package_copy

    def run(integrator, cache):
        out = subprocess.run([sys.executable, "-c", STEP_PROBE, integrator], cwd=root,
                             env=dict(env, NUMBA_CACHE_DIR=str(root / cache)),
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return [x for x in out.stdout.splitlines() if x.startswith("RESULT")][-1]

    run("rk4", "shared")
    assert run("midpoint", "shared") == run("midpoint", "fresh")


# --- packed arguments -------------------------------------------------------------------------


def test_packed_arguments_are_the_arrays_themselves_and_keep_them_alive():
    """An entry point reads a PackedArgs bundle through ``unpack``: the very arrays (in-place
    updates made after packing are seen, writes land in them), the constants of the moment of
    packing, and arrays kept alive by the PackedArgs alone."""
    import collections
    import gc

    import numpy as np

    Bundle = collections.namedtuple("Bundle", "source target scale count")

    @numba.njit(_nrt=False)
    def scaled_copy(packed):
        bundle = jit.unpack(packed)
        for i in range(bundle.count):
            bundle.target[i] = bundle.scale * bundle.source[i]
        return bundle.source.shape[0]

    with pytest.raises(numba.core.errors.TypingError):  # unpack takes a PackedArgs only
        numba.njit(lambda a: jit.unpack(a))(1.0)
    source, target = np.arange(5.0), np.zeros(5)
    packed = jit.PackedArgs(Bundle(source, target, 2.0, 4))
    source[:] = [10.0, 20.0, 30.0, 40.0, 50.0]  # after packing: seen
    assert scaled_copy(packed) == 5
    assert target.tolist() == [20.0, 40.0, 60.0, 80.0, 0.0]  # count 4: the last left alone

    # the only reference to the arrays is the PackedArgs: they stay alive and readable
    kept = jit.PackedArgs(Bundle(np.full(3, 7.0), np.zeros(3), 1.0, 3))
    gc.collect()
    junk = [np.full(3, -1.0) for _ in range(100)]  # would reuse freed memory
    assert scaled_copy(kept) == 3
    assert kept.args.target.tolist() == [7.0, 7.0, 7.0]
    del junk


def test_packed_arguments_refuse_to_pickle():
    """A PackedArgs holds memory addresses, which mean nothing in another process."""
    import pickle

    import numpy as np

    with pytest.raises(TypeError, match="does not pickle"):
        pickle.dumps(jit.PackedArgs((np.zeros(2),)))


def _compiled_store_bytes(args) -> bytes:
    """The native form of ``args`` as the compiled store writes it."""
    import numpy as np
    from numba.core.registry import cpu_target

    context = cpu_target.target_context
    size = context.get_abi_sizeof(context.get_value_type(numba.typeof(args)))
    memory = np.zeros(size, dtype=np.uint8)
    jit._store(memory.ctypes.data, args)
    return memory.tobytes()


def _packed_bytes(packed) -> bytes:
    import ctypes

    size = len(_compiled_store_bytes(packed.args))
    return ctypes.string_at(packed.address, size)


@pytest.mark.parametrize("env_id", ["particle_gym/ChainReach-v0", "particle_gym/ChainHold-v0",
                                    "particle_gym/ChainBounce-v0"])
@pytest.mark.parametrize("num_envs", [1, 70])
def test_packed_arguments_written_from_python_match_the_compiled_store(env_id, num_envs):
    """A PackedArgs of the envs' bundles (the step's and the task's scoring) is written from
    Python, byte for byte as the compiled store writes it."""
    import gymnasium as gym

    if num_envs == 1:
        batch = gym.make(env_id).unwrapped.batch
    else:
        batch = gym.make_vec(env_id, num_envs=num_envs,
                             vectorization_mode="vector_entry_point").unwrapped.batch
    system = batch.system
    step_bundle = (system.model, system.state, batch.config, batch.buffers, system.work)
    _, (score_packed,) = batch.task.scoring(batch)
    for packed in (jit.PackedArgs(step_bundle), score_packed):
        assert jit._native_words(packed.args, packed.args_type, [])
        assert _packed_bytes(packed) == _compiled_store_bytes(packed.args)


def test_packed_arguments_with_other_leaves_are_stored_by_the_compiled_store():
    """A bundle with a leaf the Python writer does not know (a bool, a float32) is stored by
    the compiled store, and the same bytes come out."""
    import numpy as np

    strided = np.arange(12.0).reshape(3, 4)[:, ::2]
    for args in [(np.zeros(3), True, 2.5), (np.float32(1.5), strided)]:
        assert not jit._native_words(args, numba.typeof(args), [])
        assert _packed_bytes(jit.PackedArgs(args)) == _compiled_store_bytes(args)
    args = (strided, (np.arange(3), 7), -0.0)  # nested, non-contiguous: written from Python
    assert jit._native_words(args, numba.typeof(args), [])
    assert _packed_bytes(jit.PackedArgs(args)) == _compiled_store_bytes(args)
