"""Compiled C for the SX loop's functions, where a C compiler exists; CasADi's VM otherwise.

The SX loop (:mod:`difik.ik.sx`) and the Tracker (:mod:`difik.ik.tracker`) evaluate CasADi SX
functions in CasADi's virtual machine, ~7 ns an instruction here. The same functions written out
as C by CasADi's code generator and compiled by the system's C compiler cost 5-10x less a row
and iteration (gcc 12 here: Panda 0.20, SO-101 best effort 0.10, Baxter's two grippers 0.16,
the G1's four frames 0.20 of the VM's time). This module does that for a few functions at a time
(one :class:`Library` per kernel: its single iteration, the seeds' evaluation and the answer's
errors; the Tracker's two tick functions), with:

- a disk cache: ``$DIFIK_CACHE_DIR``, else ``$XDG_CACHE_HOME/difik/sx``, else
  ``~/.cache/difik/sx``: one ``<name>-<hash>.so`` per library, the hash over the generated C
  (CasADi's version is in its first line), the compiler's ``--version``, the flags and the
  platform (:func:`platform_tag`: the OS and the architecture), so a second process loads it at
  once (and a changed kernel, CasADi, compiler or machine never loads a stale one); written to a
  temporary name and renamed into place, so processes that build the same library at once each
  load a whole one; at most :data:`CACHE_MAX` files, the least recently used removed first;
- a background compile: one worker thread runs the compiler (a subprocess under ``nice``, so the
  GIL and the caller's core stay free) while the callers keep evaluating in the VM, and they
  switch over between two calls once the library is built (:meth:`Library.poll`). A first call
  never waits for the compiler (1-3 s for a chain, 10-13 s for Baxter's two grippers, 16-30 s
  for the G1's four frames on this 2-core machine), and a kernel used for a handful of calls
  never pays one: the compile starts once its functions have spent :data:`COMPILE_AFTER_S` in
  the VM;
- the same arithmetic: the generated C performs the VM's operations in the VM's order, compiled
  with ``-ffp-contract=off`` (no fused multiply-add) and no fast-math, calling the same libm; the
  tests pin the two to identical answers and iteration counts;
- the VM as the fallback, automatically: no compiler (``$CC``, ``gcc`` or ``cc`` on the
  ``PATH``: silently), ``DIFIK_SX_JIT=0``, a compile error, an unloadable file or an unwritable
  cache (one warning per process) keep the VM.

``DIFIK_SX_JIT`` (read when a kernel is built): ``0`` (or ``off``) never compiles; ``1`` (or
unset: the default) loads a cached library at once, else compiles in the background past
:data:`COMPILE_AFTER_S`; ``eager`` compiles before the first evaluation and waits (benchmarks,
tests). ``DIFIK_SX_CFLAGS`` replaces the optimisation flags (part of the hash).
"""

from __future__ import annotations

import atexit
import hashlib
import os
import platform
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

ENV = "DIFIK_SX_JIT"
#: The optimisation level: ``-O2`` for libraries of up to :data:`O2_MAX` instructions, ``-O1``
#: above. Measured here (gcc 12, a row's iteration against the VM's; compile time on a busy
#: 2-core machine): Panda -O0 0.38, -O1 0.32, -O2 0.20, -O3 0.14 (1.0, 1.7, 3.3, 2.4 s);
#: SO-101 best effort 0.31, 0.14, 0.10, 0.16 (1.0, 2.9, 3.5, 2.5 s); Baxter's two grippers
#: 0.36, 0.23, 0.16, 0.16 (2.5, 11, 13, 11 s); the G1's four frames (49k instructions) -O1 0.20
#: in 27 s, -O2 0.19 in 49 s. ``-ffp-contract=off``: no fused multiply-add (the VM rounds every
#: product); ``-fno-math-errno`` only drops errno's bookkeeping (sqrt's value is the same).
CFLAGS = ("-ffp-contract=off", "-fno-math-errno")
O2_MAX = 20000
_LINK = ("-fPIC", "-shared")
#: A library is compiled once its functions have spent this long [s] in the VM (in one
#: process): a kernel used for a handful of calls never pays a compile, a loop pays it once
#: (and every later process finds it in the cache).
COMPILE_AFTER_S = 0.5
#: At most this many libraries are kept in the cache (the least recently used go first).
CACHE_MAX = 256

_lock = threading.Lock()
_warned = False
_compiler = None  # (path, version line) or False
_worker = None
_jobs: queue.Queue = queue.Queue()
_running: dict = {}  # Popen -> (partial library, source folder), for the exit hook
_exiting = False


def mode() -> str:
    """``"off"``, ``"lazy"`` (the default) or ``"eager"``, from ``$DIFIK_SX_JIT``."""
    v = os.environ.get(ENV, "1").strip().lower()
    if v in ("0", "off", "false", "no", "vm"):
        return "off"
    if v in ("eager", "sync", "2"):
        return "eager"
    return "lazy"


def cflags(instructions: int = 0) -> tuple:
    """The compiler's flags for a library of ``instructions``: ``-O2`` or ``-O1`` and
    :data:`CFLAGS`, or ``$DIFIK_SX_CFLAGS`` (split on spaces; keep ``-ffp-contract=off`` and no
    fast-math, or the answers change), then ``-fPIC -shared``."""
    v = os.environ.get("DIFIK_SX_CFLAGS")
    if v:
        return tuple(v.split()) + _LINK
    return ("-O2" if instructions <= O2_MAX else "-O1",) + CFLAGS + _LINK


def platform_tag() -> str:
    """The operating system and the machine's architecture (``linux-x86_64``): part of every
    compiled library's cache key, so that a cache shared between machines (a network home, a
    container image) never loads a library built for another one."""
    return f"{sys.platform}-{platform.machine() or 'unknown'}"


def cache_dir() -> Path:
    """Where compiled libraries are kept (see the module docs)."""
    d = os.environ.get("DIFIK_CACHE_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "difik" / "sx"


def compiler():
    """``(path, version line)`` of the C compiler, or None (no compiler: the VM)."""
    global _compiler
    if _compiler is None:
        with _lock:
            if _compiler is None:
                _compiler = _find_compiler()
    return _compiler or None


def _find_compiler():
    for name in (os.environ.get("CC"), "gcc", "cc"):
        path = shutil.which(name) if name else None
        if not path:
            continue
        try:
            out = subprocess.run([path, "--version"], check=False, capture_output=True,
                                 text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            continue
        if out.returncode == 0:
            return path, (out.stdout.splitlines() or [""])[0]
    return False


def _warn_once(msg: str):
    global _warned
    with _lock:
        if _warned:
            return
        _warned = True
    warnings.warn(f"difik: {msg}; the IK keeps CasADi's virtual machine (slower, same answers). "
                  f"Set {ENV}=0 to silence this.", RuntimeWarning, stacklevel=3)


class Library:
    """Some CasADi functions as one compiled shared library, built at most once.

    Args:
        name: a name for the file (``[a-z0-9_]``).
        functions: ``{name: casadi.Function}`` (SX functions); the library exports each under
            its name (suffixed with the hash, so that libraries never share a symbol).

    ``state``: ``"new"`` (nothing asked), ``"queued"`` (in the worker's queue or compiling),
    ``"built"`` (on disk, not yet loaded), ``"loaded"`` (:attr:`functions` are the compiled
    ones), ``"failed"`` (the VM for good). ``compile_s``: the compiler's wall time (None when
    the library came from the cache).
    """

    def __init__(self, name: str, functions: dict):
        self.name = name
        self._sx = dict(functions)
        self.state = "new"
        self.functions = None
        self.compile_s = None
        self.path = None
        self._src = None
        self._done = threading.Event()
        self._load_lock = threading.RLock()
        self._nice = False
        self.flags = None  # the compiler's flags (with the source)
        self.vm_s = 0.0  # time spent in the VM, counted by the caller (:meth:`spent`)

    # -- the source and where its library lives

    def _source(self):
        """``(C source, hash)``: generated once, on the caller's thread (CasADi's code
        generator: 0.01 s for a Panda kernel, 0.25 s for Baxter's two grippers); the source is
        dropped once the library is loaded or has failed."""
        if self._src is None:
            from .casadi_kinematics import import_casadi

            ca = import_casadi()
            cc = compiler()
            with tempfile.TemporaryDirectory(prefix="difik-sx-") as tmp:
                cg = ca.CodeGenerator("difik_sx.c", {"with_header": False})
                for f in self._sx.values():
                    cg.add(f)
                cg.generate(tmp + os.sep)
                src = Path(tmp, "difik_sx.c").read_text()
            self.flags = cflags(sum(f.n_instructions() for f in self._sx.values()))
            key = "\n".join([src, cc[1] if cc else "", " ".join(self.flags), platform_tag()])
            h = hashlib.sha256(key.encode()).hexdigest()[:20]
            # unique exported symbols: f -> f_<hash> (f_work, f_n_in, ... follow)
            names = "|".join(re.escape(n) for n in sorted(self._sx, key=len, reverse=True))
            src = re.sub(rf"\b({names})(?=\W|_)", rf"\1_{h}", src)
            self._src = (src, h)
        return self._src

    def _target(self):
        return cache_dir() / f"{self.name}-{self._source()[1]}.so"

    # -- asking for it

    def cached(self) -> bool:
        """Load the library if the cache has it (nothing is compiled); True when
        :attr:`functions` are the compiled ones after this call."""
        if self.state == "new" and self._none_cached():
            return False
        with self._load_lock:
            return self._cached()

    def _cached(self) -> bool:
        if self.state == "new":
            if mode() == "off" or compiler() is None:
                self.state = "failed"
                self._done.set()
                return False
            try:
                path = self._target()
            except Exception as exc:  # noqa: BLE001 - codegen failed: the VM
                self._fail(f"CasADi's code generation failed ({exc})")
                return False
            if path.exists():
                self.path = path
                self.state = "built"
                self._done.set()
        return self.poll() is not None

    def _none_cached(self) -> bool:
        """No library of this name in the cache at all (no need to generate the source)."""
        try:
            return not any(cache_dir().glob(f"{self.name}-*.so"))
        except OSError:
            return True

    def start(self, wait: bool = False) -> bool:
        """Load the library from the cache, or queue its compile (``wait``: and wait for it);
        True when :attr:`functions` are the compiled ones after this call."""
        with self._load_lock:
            if not self._cached() and self.state == "new":
                self.state = "queued"
                self._nice = not wait  # a background compile yields the CPU to the caller
                _submit(self)
        if wait:
            self._done.wait()
        return self.poll() is not None

    def poll(self):
        """The compiled functions once the library is built (loaded here, on the caller's
        thread), else None."""
        if self.state == "built":
            with self._load_lock:
                if self.state == "built":
                    self._load()
        return self.functions

    def spent(self, seconds: float):
        """Count ``seconds`` of VM time; starts the compile past :data:`COMPILE_AFTER_S`."""
        self.vm_s += seconds
        if self.state == "new" and self.vm_s >= COMPILE_AFTER_S:
            self.start()

    def _load(self):
        from .casadi_kinematics import import_casadi

        ca = import_casadi()
        h = self._source()[1]
        try:
            fs = {n: ca.external(f"{n}_{h}", str(self.path)) for n in self._sx}
        except Exception as exc:  # noqa: BLE001 - a broken file: the VM
            self._fail(f"could not load the compiled IK library {self.path} ({exc})")
            return
        try:
            os.utime(self.path)  # recently used: kept by the cache's pruning
        except OSError:
            pass
        self.functions = fs
        self.state = "loaded"
        self._src = (None, h)

    def _fail(self, msg):
        self.state = "failed"
        if self._src is not None:
            self._src = (None, self._src[1])
        _warn_once(msg)
        self._done.set()

    # -- on the worker thread

    def _build(self):
        src, _ = self._source()
        path = self._target()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp")
            with tempfile.TemporaryDirectory(prefix="difik-sx-") as d:
                c = Path(d, f"{self.name}.c")
                c.write_text(src)
                t0 = time.perf_counter()
                cmd = [compiler()[0], *self.flags, str(c), "-o", str(tmp), "-lm"]
                nice = shutil.which("nice") if self._nice else None
                p = subprocess.Popen([nice, "-n", "10", *cmd] if nice else cmd,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
                _running[p] = (tmp, d)
                try:
                    out, _ = p.communicate()
                finally:
                    _running.pop(p, None)
                self.compile_s = time.perf_counter() - t0
            if p.returncode != 0:
                tmp.unlink(missing_ok=True)
                if _exiting:  # stopped by the exit hook: no warning
                    self.state = "failed"
                    self._done.set()
                    return
                tail = " ".join(out.strip().splitlines()[-3:])[-300:]
                self._fail(f"the C compiler failed on the IK's generated code "
                           f"(exit {p.returncode}: {tail})")
                return
            os.replace(tmp, path)
        except OSError as exc:
            self._fail(f"could not compile the IK's C code into {path.parent} ({exc})")
            return
        self.path = path
        self.state = "built"
        self._done.set()
        _prune(path.parent)


def _submit(lib: Library):
    global _worker
    _jobs.put(lib)
    with _lock:
        if _worker is None or not _worker.is_alive():
            _worker = threading.Thread(target=_work, name="difik-sx-compile", daemon=True)
            _worker.start()


def _work():
    while True:
        lib = _jobs.get()
        try:
            lib._build()
        except Exception as exc:  # noqa: BLE001 - never let the worker die silently
            lib._fail(f"compiling the IK's C code failed ({exc!r})")


def _prune(d: Path):
    try:
        libs = sorted(d.glob("*.so"), key=lambda p: p.stat().st_mtime)
        for p in libs[:max(len(libs) - CACHE_MAX, 0)]:
            p.unlink(missing_ok=True)
    except OSError:
        pass


@atexit.register
def _stop():
    """A compile still running at exit is stopped and its partial file removed."""
    global _exiting
    _exiting = True
    for p, (tmp, d) in list(_running.items()):
        try:
            if hasattr(os, "killpg"):
                os.killpg(p.pid, signal.SIGKILL)  # the driver and its cc1, as, ld
            else:  # pragma: no cover - no process groups
                p.kill()
            p.wait(timeout=5)
            tmp.unlink(missing_ok=True)
            shutil.rmtree(d, ignore_errors=True)
        except Exception:  # noqa: BLE001, S110 - best effort at exit
            pass


# --------------------------------------------------------------------------------------------
# One function mapped over the rows of numpy arrays
# --------------------------------------------------------------------------------------------


def _bucket(R: int) -> int:
    """The row count a mapped function is built for (a few sizes serve every count)."""
    if R <= 8:
        return R
    if R <= 64:
        return -(-R // 8) * 8
    if R <= 512:
        return -(-R // 32) * 32
    return -(-R // 128) * 128


class Mapped:
    """A CasADi Function of one row (column-vector inputs, one column-vector output) evaluated
    over the rows of numpy arrays through its buffer interface, as :class:`difik.ik.sx.Rows`
    does: the map over a bucket of row counts (:func:`_bucket`) and its buffers are made once
    (per thread) and reused, so a call costs the arithmetic and a copy in and out. Compiled to
    C where a compiler exists, as the SX loop's functions are (this module: the disk
    cache, the background compile past :data:`COMPILE_AFTER_S` in the VM,
    ``DIFIK_SX_JIT``); the VM until then, and for good without a compiler."""

    def __init__(self, f, name: str):
        self.f = f
        self.widths = [int(f.size1_in(i)) for i in range(f.n_in())]
        self.out_width = int(f.size1_out(0))
        self._local = threading.local()
        self._fname = f.name()
        self.lib = Library(name, {self._fname: f})
        self._c = None  # the compiled Function in use (None: the VM)
        m = mode()
        if m != "off" and (self.lib.start(wait=True) if m == "eager" else self.lib.cached()):
            self._c = self.lib.functions[self._fname]

    def __call__(self, *args) -> np.ndarray:
        R = args[0].shape[0]
        if R == 0:
            return np.zeros((0, self.out_width))
        if self._c is None and self.lib.state == "built" and self.lib.poll() is not None:
            self._c = self.lib.functions[self._fname]  # compiled meanwhile: switch over
        c = self._c
        B = _bucket(R)
        cache = self._local.__dict__.setdefault("ws", {})
        ws = cache.get((B, c is not None))
        if ws is None:
            f = self.f if c is None else c
            fm = f.map(B) if B > 1 else f
            ins = [np.zeros((B, w)) for w in self.widths]
            out = np.zeros((B, self.out_width))
            buf, trigger = fm.buffer()
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            buf.set_res(0, memoryview(out))
            ws = cache[B, c is not None] = (ins, out, buf, trigger)  # (keeps the binding)
            if len(cache) > 48:
                cache.pop(next(iter(cache)))
        ins, out, _, trigger = ws
        for a, x in zip(ins, args):
            a[:R] = x
        if c is None:
            t0 = time.perf_counter()
            trigger()
            self.lib.spent(time.perf_counter() - t0)
        else:
            trigger()
        return out[:R].copy()
