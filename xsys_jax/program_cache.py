"""Traced programs kept on disk beside the compilation cache, so that a later process that builds the
same program skips tracing and lowering it.

JAX's persistent cache (:mod:`xsys_jax.compile_cache`) stores compiled programs, but every process
still traces and lowers its programs to find them there: for the training round at the paper layout
that is seconds before the first round starts. :func:`jit` is ``jax.jit`` for the learner's large
programs with one more level of cache: the first process to build a program exports it
(``jax.export``, the lowered module with its argument and result shapes) into ``programs/`` of the
compilation cache's folder; a later process with the same key reads it and calls it instead of tracing
``fn``. The module read back is the one that was lowered, so the results are those of tracing anew.

The key is everything tracing could depend on: the program's name and static arguments (their value,
with functions by their module, name and closure), the arguments' tree, shapes and dtypes (not JAX's
weak types: the module is exported for strong ones, and weakly typed arguments are made strong), the
package's source files, the package's module constants whose values differ from their source's (as a
script that sets ``segment_kernel.MAX_CHUNK_BYTES`` before training changes them), JAX's version and flags
(but the cache's, the logs' and the source paths' canonicalization, which holds the folder), the platform
and its devices, and the switches of the Pallas kernels. It is off where the compilation cache is off, for arguments spread over several devices,
and for any program that cannot be exported or read back (it is then traced as by ``jax.jit``).
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import functools
import hashlib
import os
import pickle
import re
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

__all__ = ["jit", "Program", "folder", "key_of"]

_TRITON = "__gpu$xla.gpu.triton"  # the custom call of Pallas's Triton kernels


def folder() -> Path | None:
    """``programs/`` in JAX's compilation cache folder while the cache is on, else None."""
    cache = jax.config.jax_compilation_cache_dir
    return Path(cache) / "programs" if cache else None


@functools.cache
def _source_digest() -> str:
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


_CONSTANT = re.compile(r"_?[A-Z][A-Z0-9_]*")  # a module constant's name
_LITERAL = (ast.Expression, ast.Constant, ast.Tuple, ast.UnaryOp, ast.BinOp, ast.operator, ast.unaryop, ast.Load)


@functools.cache
def _source_constants(path: str) -> dict[str, Any]:
    """The constants a module's source binds at its top level to literals or arithmetic on them
    (``NAME = 1 << 30``, ``NAME: int = 4``), by name."""
    out = {}
    for node in ast.parse(Path(path).read_bytes()).body:
        target = node.targets[0] if isinstance(node, ast.Assign) and len(node.targets) == 1 else getattr(node, "target", None)
        value = getattr(node, "value", None)
        if not (isinstance(target, ast.Name) and _CONSTANT.fullmatch(target.id) and value is not None):
            continue
        expr = ast.Expression(value)
        if all(isinstance(n, _LITERAL) for n in ast.walk(expr)):
            try:
                out[target.id] = eval(compile(expr, path, "eval"), {"__builtins__": {}})  # noqa: S307  literals only
            except Exception:  # noqa: BLE001  arithmetic that fails (1 / 0): not a constant
                continue
    return out


@functools.cache
def _package_constants(name: str, path: str | None) -> dict[str, Any]:
    """:func:`_source_constants` of module ``name`` at ``path`` if it is one of the package's source files."""
    if not (name == "xsys_jax" or name.startswith("xsys_jax.")) or not path or not path.endswith(".py"):
        return {}
    resolved = Path(path).resolve()
    return _source_constants(str(resolved)) if Path(__file__).resolve().parent in resolved.parents else {}


def _changed_constants() -> str:
    """The package's module constants, in the modules imported so far, whose values are not those their
    source gives them: ``module.NAME=value`` lines, sorted (empty when none changed). ValueError for a
    value with no stable text."""
    lines = []
    for name, module in sorted((k, m) for k, m in list(sys.modules.items()) if k.startswith("xsys_jax")):
        for const, value in _package_constants(name, getattr(module, "__file__", None)).items():
            live = getattr(module, const, None)
            if type(live) is not type(value) or live != value:
                lines.append(f"{name}.{const}={_stable(live)}")
    return "\n".join(lines)


def _stable(obj: Any, depth: int = 0) -> str:
    """A text of ``obj`` that is the same in every process for equal values, or ValueError."""
    if depth > 20:
        raise ValueError("too deep")
    rec = functools.partial(_stable, depth=depth + 1)
    if obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        return repr(obj)
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(obj)
        return f"array({a.dtype},{a.shape},{hashlib.sha256(a.tobytes()).hexdigest()})"
    if isinstance(obj, functools.partial):
        return f"partial({rec(obj.func)},{rec(obj.args)},{rec(sorted(obj.keywords.items()))})"
    if callable(obj) and hasattr(obj, "__code__"):
        cells = [c.cell_contents for c in (obj.__closure__ or ())]
        return f"fn({obj.__module__}.{obj.__qualname__},{rec(cells)},{rec(obj.__defaults__)})"
    if isinstance(obj, type) or (callable(obj) and hasattr(obj, "__qualname__")):
        return f"ref({getattr(obj, '__module__', '')}.{obj.__qualname__})"
    if dataclasses.is_dataclass(obj):
        fields = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
        return f"{type(obj).__qualname__}({rec(fields)})"
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return f"{type(obj).__qualname__}({rec(list(zip(obj._fields, obj)))})"
    if isinstance(obj, (list, tuple)):
        return "[" + ",".join(rec(x) for x in obj) + "]"
    if isinstance(obj, dict):
        return "{" + ",".join(f"{rec(k)}:{rec(v)}" for k, v in sorted(obj.items(), key=lambda kv: repr(kv[0]))) + "}"
    text = repr(obj)
    if re.search(r"0x[0-9a-f]{6,}", text):
        raise ValueError(f"no stable text for {type(obj).__qualname__}")
    return text


@functools.cache
def _jaxlib_version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return ""


def _kernel_switches() -> str:
    from xsys_jax.learn import policy_kernel, segment_kernel
    from xsys_jax.system import kinematics_kernel

    return repr({m.__name__: m.enabled() for m in (policy_kernel, segment_kernel, kinematics_kernel)})


def key_of(name: str, static: tuple, args: tuple) -> str:
    """The key of program ``name`` with ``static`` arguments on ``args`` (see the module's docstring)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = [(a.shape, str(a.dtype)) for a in map(_abstract, leaves)]
    flags = {k: v for k, v in jax.config.values.items()
             if "cache" not in k and "log" not in k and k != "jax_hlo_source_file_canonicalization_regex"}
    devices = [(d.platform, getattr(d, "device_kind", "")) for d in jax.devices()]
    parts = [name, _stable(static), str(tree), repr(shapes), _source_digest(), jax.__version__,
             _jaxlib_version(), _stable(flags), repr(devices),
             _kernel_switches(), _changed_constants()]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]


def _spread(args: tuple) -> bool:
    return any(isinstance(x, jax.Array) and len(x.sharding.device_set) > 1 for x in jax.tree_util.tree_leaves(args))


def _canonical(x):
    """An argument as the module's results are: a JAX array of a strong type (the module was exported for
    strong types) committed to its device, so that a round fed the last round's state finds the program
    the first round compiled rather than compiling it again for other argument types."""
    if not isinstance(x, jax.Array):
        x = jax.numpy.asarray(x)
    if getattr(x, "weak_type", False):
        x = jax.numpy.asarray(x, x.dtype)
    if not x.committed:
        x = jax.device_put(x, jax.sharding.SingleDeviceSharding(next(iter(x.sharding.device_set))))
    return x


def _abstract(x, sharding=None):
    """The shape and (canonical) dtype of an argument or of a ``jax.ShapeDtypeStruct``."""
    dtype = x.dtype if hasattr(x, "dtype") else jax.numpy.result_type(x)
    if not jax.dtypes.issubdtype(dtype, jax.dtypes.extended):
        dtype = jax.dtypes.canonicalize_dtype(dtype)
    return jax.ShapeDtypeStruct(np.shape(x), dtype, sharding=sharding)


class Program:
    """``jax.jit(fn)`` whose traced module is kept on disk under :func:`folder` (see the module's
    docstring); called, or lowered with :meth:`lower`, like the jitted function."""

    def __init__(self, fn: Callable, name: str, static: tuple = ()):
        self._jitted = jax.jit(fn)
        self._fn, self._name, self._static = fn, name, static
        self._loaded: dict[str, tuple[Callable, Any] | None] = {}  # key -> (call on leaves, out tree) or None
        self._lock = threading.Lock()

    def __call__(self, *args):
        got = self._get(args)
        if got is None:
            return self._jitted(*args)
        call, out_tree = got
        return jax.tree_util.tree_unflatten(out_tree, call(*[_canonical(x) for x in jax.tree_util.tree_leaves(args)]))

    def lower(self, *args):
        """The lowered program (``.compile()`` it), for arguments or their shapes; a later call on such
        arguments finds it compiled, and the compiled program takes the same arguments as this one."""
        got = self._get(args)
        if got is None:
            return self._jitted.lower(*args)
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])  # where _canonical commits the arguments
        return _Lowered(got[0].lower(*[_abstract(x, device) for x in jax.tree_util.tree_leaves(args)]), got[1])

    def _get(self, args: tuple):
        root = folder()
        if root is None or _spread(args):
            return None
        try:
            key = key_of(self._name, self._static, args)
        except ValueError:
            return None
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = self._load_or_export(root, key, args)
            return self._loaded[key]

    def _load_or_export(self, root: Path, key: str, args: tuple):
        try:
            from jax import export
        except ImportError:
            return None
        path = root / f"{self._name}-{key}.bin"
        refused = path.with_suffix(".none")  # an export that failed: later processes trace without trying
        if refused.exists():
            return None
        if path.exists():
            try:
                head, _, body = path.read_bytes().partition(b"\n")
                out_tree = pickle.loads(bytes.fromhex(head.decode()))
                return jax.jit(export.deserialize(bytearray(body)).call), out_tree
            except Exception:  # noqa: BLE001  an entry cut short or of another version: export it again
                path.unlink(missing_ok=True)
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        box = {}

        def flat(*xs):
            out = self._fn(*jax.tree_util.tree_unflatten(in_tree, xs))
            ys, box["tree"] = jax.tree_util.tree_flatten(out)
            return tuple(ys)

        try:
            exported = export.export(jax.jit(flat), disabled_checks=[export.DisabledSafetyCheck.custom_call(_TRITON)])(
                *[_abstract(x) for x in leaves])
            blob = pickle.dumps(box["tree"]).hex().encode() + b"\n" + bytes(exported.serialize())
        except ImportError:  # no serializer installed: traced as by jax.jit
            return None
        except Exception:  # noqa: BLE001  not exportable: traced as by jax.jit, here and in later processes
            with contextlib.suppress(OSError):  # a read-only folder: later processes try again
                root.mkdir(parents=True, exist_ok=True)
                refused.touch()
            return None
        with contextlib.suppress(OSError):  # a read-only folder: this process uses the export, the next traces
            root.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_bytes(blob)
            tmp.replace(path)
        return jax.jit(exported.call), box["tree"]


class _Lowered:
    """A loaded module's lowering, whose :meth:`compile` gives a program called on the original (nested)
    arguments rather than on the module's flat leaves."""

    def __init__(self, lowered, out_tree):
        self._lowered, self._out_tree = lowered, out_tree

    def compile(self):
        return _Compiled(self._lowered.compile(), self._out_tree)

    def __getattr__(self, name):
        return getattr(self._lowered, name)


class _Compiled:
    def __init__(self, compiled, out_tree):
        self._compiled, self._out_tree = compiled, out_tree

    def __call__(self, *args):
        leaves = [_canonical(x) for x in jax.tree_util.tree_leaves(args)]
        return jax.tree_util.tree_unflatten(self._out_tree, self._compiled(*leaves))

    def __getattr__(self, name):  # cost_analysis, memory_analysis, as_text
        return getattr(self._compiled, name)


def jit(fn: Callable, name: str, *static) -> Program:
    """:class:`Program` of ``fn`` named ``name`` (a file name's part); ``static``: the values ``fn`` was
    built from (a learner, say), part of the key."""
    return Program(fn, name, tuple(static))
