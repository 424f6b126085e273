"""Compile a CasADi Function to a shared library once, and reuse it (content-hashed cache).

CasADi's virtual machine runs the closed-loop rollout about 4x slower than compiled
code (see ``bench/``). The library is keyed by the Function's content: the hash of
``Function.serialize()`` (the whole graph, names and options; stable across processes),
the gcc flags and the code generator's version tag, so an unchanged graph compiles once
per machine and a cached one loads without generating its C (serialising the closed-loop
step measured 1 ms against 11-32 ms of code generation). A Function that cannot be
serialised is keyed by its generated C instead; the cache lives in ``$XDG_CACHE_HOME/backstep`` (default
``~/.cache/backstep``) and can be deleted at any time. :func:`compiled_loop` loops a step Function over
samples in C (the simulator's inner loop), without the copies ``mapaccum`` makes.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["compiled", "compiled_map", "cache_dir", "content_key", "shared_library",
           "BufferedFunction", "map_columns", "compile_many", "CompiledLoop", "compiled_loop",
           "is_loop_compiled", "column_function", "DEFAULT_FLAGS", "MapSpec", "LoopSpec"]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "backstep" / f"casadi-{ca.__version__}"
    path.mkdir(parents=True, exist_ok=True)
    return path


_LOADED: dict[tuple[int, tuple[str, ...]], tuple[ca.Function, ca.Function]] = {}

#: The flags :func:`compiled`, :func:`compiled_map`, :func:`map_columns` and
#: :func:`compiled_loop` use when not told otherwise (the simulator's).
DEFAULT_FLAGS: tuple[str, ...] = ("-O2",)


#: Part of every cache key: change it whenever the C generated from the same graph changes
#: (the code generator's options here; :func:`compiled_loop` adds its template's text).
_CODEGEN_TAG = "backstep-codegen-1 with_header=False"


def content_key(f: ca.Function, flags: tuple[str, ...], extra: str = "") -> str | None:
    """The cache key of ``f`` compiled with ``flags``: a hash of its serialised graph (None
    when it cannot be serialised, e.g. a Callback: then its C is hashed)."""
    try:
        text = f.serialize()
    except RuntimeError:
        return None
    h = hashlib.sha256(_CODEGEN_TAG.encode())
    for part in (text, " ".join(flags), extra):
        h.update(b"\0" + part.encode())
    return h.hexdigest()[:20]


def _cached(name: str, key: str | None) -> Path | None:
    """The cached library of ``name`` under ``key``, if gcc built it before."""
    if key is None or (shutil.which("gcc") or shutil.which("cc")) is None:
        return None
    so = cache_dir() / f"{name}_{key}.so"
    return so if so.exists() else None


def compiled(f: ca.Function, *, flags: tuple[str, ...] = DEFAULT_FLAGS) -> ca.Function:
    """``f`` as compiled C loaded with ``casadi.external``, or ``f`` itself without gcc.

    The result has the same name, inputs and outputs (and derivatives are not
    needed of it: use it for evaluation only). Within a process the loaded library is
    kept for the Function object (which the cache keeps alive, so its id is not reused).
    """
    key = (id(f), flags)
    if key in _LOADED:
        return _LOADED[key][1]
    out = _compile(f, flags)
    _LOADED[key] = (f, out)
    return out


def compiled_map(f: ca.Function, n: int, *, flags: tuple[str, ...] = DEFAULT_FLAGS) -> ca.Function:
    """``f.map(n)`` compiled (cached per Function object, n and flags)."""
    key = (id(f), ("map", str(n), *flags))
    if key not in _LOADED:
        _LOADED[key] = (f, compiled(f.map(n), flags=flags))
    return _LOADED[key][1]


def is_compiled(f: ca.Function, n: int | None = None, flags: tuple[str, ...] = DEFAULT_FLAGS) -> bool:
    """Whether :func:`compiled` (or :func:`compiled_map` with ``n``) has ``f`` loaded."""
    key = (id(f), ("map", str(n), *flags)) if n is not None else (id(f), flags)
    return key in _LOADED


def column_function(f: ca.Function, name: str, order: Sequence[int] | None = None
                    ) -> ca.Function:
    """``f`` (SX) with every input and output a dense column (a matrix as its entries,
    column-major: the same memory) and its inputs in ``order`` (default theirs): the
    shape :func:`compiled_loop` takes, with the same operations as ``f``."""
    ins = [ca.SX.sym(f.name_in(i), f.numel_in(i)) for i in range(f.n_in())]
    args = [ca.reshape(v, f.size1_in(i), f.size2_in(i)) for i, v in enumerate(ins)]
    outs = [ca.reshape(o, o.numel(), 1) for o in f(*args)]
    order = list(range(f.n_in())) if order is None else list(order)
    return ca.Function(name, [ins[i] for i in order], outs, [f.name_in(i) for i in order],
                       f.name_out())


def is_loop_compiled(step: ca.Function, n_carry: int, n_sequences: int,
                     flags: tuple[str, ...] = DEFAULT_FLAGS) -> bool:
    """Whether :func:`compiled_loop` has this loop loaded (or knows it cannot be)."""
    return (id(step), n_carry, n_sequences, flags) in _LOOPS


MapSpec = tuple[ca.Function, int] | tuple[ca.Function, int, tuple[str, ...]]
LoopSpec = tuple[ca.Function, int, int] | tuple[ca.Function, int, int, tuple[str, ...]]


def compile_many(functions: Sequence[ca.Function], maps: Sequence[MapSpec] = (),
                 *, flags: tuple[str, ...] = DEFAULT_FLAGS, workers: int | None = None,
                 flags_for: Callable[[ca.Function], tuple[str, ...]] | None = None,
                 loops: Sequence[LoopSpec] = ()) -> None:
    """Compile several Functions (``f.map(n)`` of others, ``(f, n[, flags])``, and
    :func:`compiled_loop` s of ``(step, n_carry, n_sequences[, flags])``) at once, gcc in
    parallel.

    Afterwards :func:`compiled`, :func:`compiled_map` and :func:`compiled_loop` (with the
    same flags: ``flags``, or a map's or loop's own) find them loaded. ``flags_for`` may
    choose other gcc flags for some Functions and maps (the cache then holds them under
    those). Generating the C is serial (CasADi); the compilers run on every core
    (``workers``, default all), the largest sources first.
    """
    # A job: (memo key, the Function asked for, what is compiled, flags, library name,
    # the writer of its C into a folder); loops are memoised in _LOOPS, the others in _LOADED.
    Job = tuple[Any, ca.Function, ca.Function, tuple[str, ...], str, Callable[[Path], Path]]

    jobs: list[Job] = []
    loop_jobs: list[Job] = []
    for f in functions:
        if (id(f), flags) not in _LOADED:
            jobs.append(((id(f), flags), f, f, flags_for(f) if flags_for else flags, f.name(),
                         functools.partial(_function_source, f)))
    for f, n, *own in maps:
        fl = tuple(own[0]) if own else flags
        key = (id(f), ("map", str(n), *fl))
        if key not in _LOADED:
            g = f.map(n)
            jobs.append((key, f, g, flags_for(f) if flags_for else fl, g.name(),
                         functools.partial(_function_source, g)))
    for step, n_carry, n_seq, *own in loops:
        fl = tuple(own[0]) if own else flags
        memo = (id(step), n_carry, n_seq, fl)
        if memo not in _LOOPS:
            _check_loop_step(step, n_carry, n_seq)
            loop_jobs.append((memo, step, step, fl, f"{step.name()}_loop",
                              functools.partial(_loop_source, step, n_carry, n_seq)))
    every = jobs + loop_jobs
    if not every:
        return
    keys = [content_key(j[2], j[3]) for j in jobs] + \
        [_loop_key(j[2], j[0][1], j[0][2], j[3]) for j in loop_jobs]
    libs: list[Path | None] = [_cached(j[4], k) for j, k in zip(every, keys, strict=True)]
    # One build per distinct content (different Function objects can hold the same graph,
    # e.g. the plants of scenarios that differ only in numbers); the others share it.
    first: dict[str, int] = {}
    todo = []
    for i, (so, k) in enumerate(zip(libs, keys, strict=True)):
        if so is None and (k is None or first.setdefault(k, i) == i):
            todo.append(i)
    with tempfile.TemporaryDirectory() as tmp:
        sources = []
        for i in todo:
            folder = Path(tmp) / str(i)
            folder.mkdir()
            sources.append(every[i][5](folder))
        # The largest sources first (gcc's time grows with them): a long build started
        # last would leave the other cores idle at the end.
        order = sorted(range(len(todo)), key=lambda j: -sources[j].stat().st_size)
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1
                                                   ) as pool:
            try:
                done = dict(zip(order, pool.map(
                    lambda j: shared_library(sources[j], every[todo[j]][4], every[todo[j]][3],
                                             keys[todo[j]]), order), strict=True))
                built = [done[j] for j in range(len(todo))]
            except BaseException:  # Ctrl-C, SIGTERM: the queued builds are not started
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        for i, so in zip(todo, built, strict=True):
            libs[i] = so
        for i, k in enumerate(keys):
            if libs[i] is None and k is not None:
                libs[i] = libs[first[k]]
    for (key, f, g, *_), so in zip(jobs, libs[:len(jobs)], strict=True):
        loaded = g if so is None else ca.external(g.name(), str(so))
        if len(key[1]) > 1 and key[1][0] == "map":
            _LOADED[(id(g), tuple(key[1][2:]))] = (g, loaded)
        _LOADED[key] = (f, loaded)
    for (memo, step, _, _, _, _), so in zip(loop_jobs, libs[len(jobs):], strict=True):
        _LOOPS[memo] = (step, None if so is None else CompiledLoop(step, memo[1], memo[2], so))


def shared_library(source: Path, name: str, flags: tuple[str, ...], key: str | None = None
                   ) -> Path | None:
    """Compile a C file into the cache under ``key`` (default: a hash of the file's content
    and the flags); None without gcc or when gcc fails (a warning says why)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        warnings.warn("no C compiler found: running in CasADi's virtual machine", stacklevel=3)
        return None
    if key is None:
        key = hashlib.sha256(source.read_bytes() + " ".join(flags).encode()).hexdigest()[:20]
    so = cache_dir() / f"{name}_{key}.so"
    if so.exists():
        return so
    with tempfile.TemporaryDirectory() as tmp:
        tmp_so = Path(tmp) / "out.so"
        proc = subprocess.run([cc, *flags, "-shared", "-fPIC", str(source), "-o", str(tmp_so),
                               "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            warnings.warn(f"compiling {name} failed, using the VM: {proc.stderr[:500]}",
                          stacklevel=3)
            return None
        # Atomic publish: concurrent processes never load a half-written library.
        partial = so.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(tmp_so, partial)
        os.replace(partial, so)
    return so


def _compile(f: ca.Function, flags: tuple[str, ...]) -> ca.Function:
    key = content_key(f, flags)
    so = _cached(f.name(), key)
    if so is not None:
        return ca.external(f.name(), str(so))
    with tempfile.TemporaryDirectory() as tmp:
        so = shared_library(_function_source(f, Path(tmp)), f.name(), flags, key)
    return f if so is None else ca.external(f.name(), str(so))


def _function_source(f: ca.Function, folder: Path) -> Path:
    """The C of ``f`` (no header), written into ``folder``."""
    cg = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    cg.add(f)
    cg.generate(str(folder) + "/")
    return folder / f"{f.name()}.c"


class BufferedFunction:
    """Call a Function on preallocated numpy arrays, without DM conversion.

    Every array must be float64 and laid out as CasADi stores the input or output
    (column-major: a C-contiguous vector, or a Fortran-ordered matrix or a contiguous
    column slice of one). Its shape is checked against the Function's at each call.
    A non-zero return code of the evaluation raises ``RuntimeError``.
    """

    def __init__(self, f: ca.Function):
        self.function = f
        self._buf, self._eval = f.buffer()
        self._shapes_in = [(f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
        self._shapes_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._labels_in = [f"{f.name()} {f.name_in(i)}" for i in range(f.n_in())]
        self._labels_out = [f"{f.name()} {f.name_out(i)}" for i in range(f.n_out())]
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"{f.name()}: input {f.name_in(i)} is sparse")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise ValueError(f"{f.name()}: output {f.name_out(i)} is sparse")

    @staticmethod
    def _view(a: np.ndarray, shape: tuple[int, int], what: str) -> memoryview:
        if a.dtype != np.float64:
            raise TypeError(f"{what}: expected float64, got {a.dtype}")
        if a.size != shape[0] * shape[1] or (a.ndim == 2 and a.shape != shape):
            raise ValueError(f"{what}: expected shape {shape}, got {a.shape}")
        if a.ndim == 2 and not a.flags.f_contiguous:
            raise ValueError(f"{what}: expected a column-major (Fortran-ordered) array")
        if a.ndim <= 1 and not a.flags.c_contiguous:
            raise ValueError(f"{what}: expected a contiguous vector")
        flat: Any = a.reshape(-1, order="F") if a.ndim == 2 else a
        return memoryview(flat)

    def __call__(self, args: list[np.ndarray], outs: list[np.ndarray]) -> None:
        if len(args) != len(self._shapes_in) or len(outs) != len(self._shapes_out):
            f = self.function
            raise ValueError(f"{f.name()}: expected {f.n_in()} inputs and {f.n_out()} outputs")
        for i, a in enumerate(args):
            self._buf.set_arg(i, self._view(a, self._shapes_in[i], self._labels_in[i]))
        for i, r in enumerate(outs):
            self._buf.set_res(i, self._view(r, self._shapes_out[i], self._labels_out[i]))
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (return code"
                               f" {self._buf.ret()})")


_BUFFERED: dict[tuple[int, int, tuple[str, ...]], BufferedFunction] = {}


def map_columns(f: ca.Function, *args: np.ndarray, flags: tuple[str, ...] = DEFAULT_FLAGS
                ) -> list[np.ndarray]:
    """``f`` evaluated column by column (compiled ``map``, buffered, no DM conversion).

    Each argument is a matrix with one column per point (N columns), or a single column
    repeated for every point. Returns one Fortran-ordered array (rows, N) per output.
    """
    cols = [np.atleast_2d(np.asarray(a, dtype=float).T).T if np.ndim(a) <= 1 else
            np.asarray(a, dtype=float) for a in args]
    n = max(c.shape[1] for c in cols)
    full = [np.asfortranarray(np.broadcast_to(c, (c.shape[0], n)) if c.shape[1] == 1 else c)
            for c in cols]
    key = (id(f), n, flags)
    if key not in _BUFFERED:
        _BUFFERED[key] = BufferedFunction(compiled_map(f, n, flags=flags))
    call = _BUFFERED[key]
    mapped = call.function
    outs = [np.zeros((mapped.size1_out(i), mapped.size2_out(i)), order="F")
            for i in range(mapped.n_out())]
    call(full, outs)
    return outs


_LOOP_C = r"""
/* backstep: the step above iterated over n samples, in place (no copies). */
static const int bs_loop_in_size[%(n_in)d] = {%(in_sizes)s};
static const int bs_loop_out_size[%(n_out)d] = {%(out_sizes)s};

CASADI_SYMBOL_EXPORT int bs_loop(int n, const casadi_real** seq, casadi_real** out) {
  const casadi_real* arg[%(sz_arg)d];
  casadi_real* res[%(sz_res)d];
  casadi_int iw[%(sz_iw)d + 1];
  casadi_real w[%(sz_w)d + 1];
  int i, k;
  for (i = 0; i < %(sz_arg)d; ++i) arg[i] = 0;
  for (i = 0; i < %(sz_res)d; ++i) res[i] = 0;
  for (k = 0; k < n; ++k) {
    for (i = 0; i < %(n_carry)d; ++i)
      arg[i] = k == 0 ? seq[i] : out[i] + (k - 1) * bs_loop_out_size[i];
    for (i = %(n_carry)d; i < %(seq_end)d; ++i) arg[i] = seq[i] + k * bs_loop_in_size[i];
    for (i = %(seq_end)d; i < %(n_in)d; ++i) arg[i] = seq[i];
    for (i = 0; i < %(n_out)d; ++i) res[i] = out[i] + k * bs_loop_out_size[i];
    if (%(name)s(arg, res, iw, w, 0)) return k + 1;
  }
  return 0;
}
"""


class CompiledLoop:
    """A step Function iterated over samples in compiled C, writing in place.

    The step's first ``n_carry`` outputs are its next carried inputs (the state); its
    next ``n_sequences`` inputs take one column per sample; the remaining inputs are
    constants. Calling it with the initial carried values, the per-sample matrices and
    the constants fills the output matrices (one column per sample), as
    ``step.mapaccum`` would, but without the copies its generated code makes at every
    level (measured: half the cost of a 5 kHz closed loop, ``bench/bench_simulation.py``).
    Arrays are checked as by :class:`BufferedFunction`; a failed step raises
    ``RuntimeError`` naming the sample.
    """

    def __init__(self, step: ca.Function, n_carry: int, n_sequences: int, library: Path):
        self.step = step
        self.n_carry, self.n_sequences = n_carry, n_sequences
        self._lib = ctypes.CDLL(str(library))
        self._fn = self._lib.bs_loop
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
        self._size_in = [step.size1_in(i) for i in range(step.n_in())]
        self._size_out = [step.size1_out(i) for i in range(step.n_out())]
        self._labels_in = [f"{step.name()} {step.name_in(i)}" for i in range(step.n_in())]
        self._labels_out = [f"{step.name()} {step.name_out(i)}" for i in range(step.n_out())]

    @staticmethod
    def _pointer(a: np.ndarray, rows: int, cols: int | None, what: str) -> int:
        if a.dtype != np.float64:
            raise TypeError(f"{what}: expected float64, got {a.dtype}")
        if cols is None:
            if a.size != rows or not a.flags.c_contiguous:
                raise ValueError(f"{what}: expected a contiguous vector of {rows}, got"
                                 f" shape {a.shape}")
        elif a.shape != (rows, cols) or not a.flags.f_contiguous:
            raise ValueError(f"{what}: expected a column-major ({rows}, {cols}) array, got"
                             f" shape {a.shape}")
        return int(a.ctypes.data)

    def __call__(self, args: Sequence[np.ndarray], outs: Sequence[np.ndarray], n: int) -> None:
        """Run ``n`` samples: ``args`` as the step's inputs (sequences with n columns),
        ``outs`` the step's outputs (n columns each)."""
        if len(args) != len(self._size_in) or len(outs) != len(self._size_out):
            raise ValueError(f"{self.step.name()}: expected {len(self._size_in)} inputs and"
                             f" {len(self._size_out)} outputs")
        if n < 1:
            raise ValueError(f"{self.step.name()}: expected at least one sample, got {n}")
        seq = range(self.n_carry, self.n_carry + self.n_sequences)
        # The pointer tables are the call's own: one loop may run in several threads at
        # once (the tuning's terms; the C keeps its work arrays on the stack).
        argv = (ctypes.c_void_p * len(self._size_in))(*[
            self._pointer(a, self._size_in[i], n if i in seq else None, self._labels_in[i])
            for i, a in enumerate(args)])
        resv = (ctypes.c_void_p * len(self._size_out))(*[
            self._pointer(r, self._size_out[i], n, self._labels_out[i])
            for i, r in enumerate(outs)])
        failed = self._fn(n, argv, resv)
        if failed:
            raise RuntimeError(f"{self.step.name()}: evaluation failed at sample {failed - 1}")


_LOOPS: dict[tuple[int, int, int, tuple[str, ...]], tuple[ca.Function, CompiledLoop | None]] = {}


def compiled_loop(step: ca.Function, n_carry: int, n_sequences: int, *,
                  flags: tuple[str, ...] = DEFAULT_FLAGS) -> CompiledLoop | None:
    """:class:`CompiledLoop` of ``step`` (cached), or None without a working gcc.

    ``step`` must have dense column inputs and outputs, its first ``n_carry`` outputs
    shaped as its first ``n_carry`` inputs.
    """
    memo = (id(step), n_carry, n_sequences, flags)
    if memo in _LOOPS:
        return _LOOPS[memo][1]
    _check_loop_step(step, n_carry, n_sequences)
    loop = None
    key = _loop_key(step, n_carry, n_sequences, flags)
    so = _cached(f"{step.name()}_loop", key)
    if so is None:
        with tempfile.TemporaryDirectory() as tmp:
            so = shared_library(_loop_source(step, n_carry, n_sequences, Path(tmp)),
                                f"{step.name()}_loop", flags, key)
    if so is not None:
        loop = CompiledLoop(step, n_carry, n_sequences, so)
    _LOOPS[memo] = (step, loop)
    return loop


def _check_loop_step(step: ca.Function, n_carry: int, n_sequences: int) -> None:
    """``step`` fits :class:`CompiledLoop` (dense columns, carried sizes equal)."""
    for i in range(step.n_in()):
        if not step.sparsity_in(i).is_dense() or step.size2_in(i) != 1:
            raise ValueError(f"{step.name()}: input {step.name_in(i)} must be a dense column")
    for i in range(step.n_out()):
        if not step.sparsity_out(i).is_dense() or step.size2_out(i) != 1:
            raise ValueError(f"{step.name()}: output {step.name_out(i)} must be a dense column")
    if not 0 <= n_carry <= min(step.n_in(), step.n_out()) or not (
            0 <= n_sequences <= step.n_in() - n_carry):
        raise ValueError(f"{step.name()}: n_carry = {n_carry}, n_sequences = {n_sequences} do"
                         f" not fit {step.n_in()} inputs and {step.n_out()} outputs")
    for i in range(n_carry):
        if step.size1_in(i) != step.size1_out(i):
            raise ValueError(f"{step.name()}: carried input {step.name_in(i)} and output"
                             f" {step.name_out(i)} differ in size")


def _loop_key(step: ca.Function, n_carry: int, n_sequences: int, flags: tuple[str, ...]
              ) -> str | None:
    return content_key(step, flags, f"{_LOOP_C} {n_carry} {n_sequences}")


def _loop_source(step: ca.Function, n_carry: int, n_sequences: int, folder: Path) -> Path:
    """The C of ``step`` with the loop over samples appended, written into ``folder``."""
    cg = ca.CodeGenerator(f"{step.name()}_loop.c", {"with_header": False})
    cg.add(step)
    cg.generate(str(folder) + "/")
    source = folder / f"{step.name()}_loop.c"
    with source.open("a") as fh:
        fh.write(_LOOP_C % {
            "name": step.name(), "n_in": step.n_in(), "n_out": step.n_out(),
            "in_sizes": ", ".join(str(step.size1_in(i)) for i in range(step.n_in())),
            "out_sizes": ", ".join(str(step.size1_out(i)) for i in range(step.n_out())),
            "sz_arg": step.sz_arg(), "sz_res": step.sz_res(), "sz_iw": step.sz_iw(),
            "sz_w": step.sz_w(), "n_carry": n_carry, "seq_end": n_carry + n_sequences})
    return source
