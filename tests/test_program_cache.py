"""Traced programs kept on disk (xsys_jax/program_cache.py): read back, they give what tracing gives, and
their key follows what tracing depends on."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import program_cache
from xsys_jax.learn import segment_kernel


class State(NamedTuple):
    w: jax.Array
    key: jax.Array
    step: jax.Array


TRACED = []  # one entry each time `step` is traced


def step(scale, state: State, x: jax.Array) -> tuple[State, jax.Array]:
    TRACED.append(1)
    key, sub = jax.random.split(state.key)
    noise = jax.random.normal(sub, x.shape)
    y = jnp.tanh(x @ state.w) * scale + noise
    return State(state.w + 0.1 * jnp.mean(y), key, state.step + 1), y


def make(scale: float = 2.0) -> program_cache.Program:
    import functools

    return program_cache.jit(jax.vmap(functools.partial(step, scale)), "test-step", scale)


def args(n: int = 3):
    keys = jax.random.split(jax.random.key(0), n)
    state = State(jnp.ones((n, 4, 4)) * 0.5, keys, jnp.zeros((n,), jnp.int32))
    return state, jnp.arange(n * 2 * 4, dtype=jnp.float32).reshape(n, 2, 4) / 10.0


def leaves(tree):
    return [np.asarray(jax.random.key_data(a) if jnp.issubdtype(a.dtype, jax.dtypes.prng_key) else a)
            for a in jax.tree_util.tree_leaves(tree)]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """The programs' folder in ``tmp_path`` (JAX's own compilation cache stays off: it is set once a process)."""
    monkeypatch.setattr(program_cache, "folder", lambda: tmp_path / "programs")
    return tmp_path / "programs"


def test_a_program_read_back_is_not_traced_and_gives_what_tracing_gives(cache):
    import functools

    want = jax.jit(jax.vmap(functools.partial(step, 2.0)))(*args())
    TRACED.clear()
    first = make()(*args())  # exported, written, called
    assert TRACED == [1] and len(list(cache.glob("test-step-*.bin"))) == 1
    again = make()(*args())  # another Program, as in a later process: read back, not traced
    assert TRACED == [1]
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(want)
    for got in (first, again):
        for a, b in zip(leaves(got), leaves(want)):
            np.testing.assert_array_equal(a, b)


def test_lowered_from_shapes_a_later_call_finds_it_compiled(cache, caplog):
    import logging

    make()(*args())  # the entry on disk
    prog = make()
    shapes = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args())
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            prog.lower(*shapes).compile()
            compiled = [r for r in caplog.records if "Compiling" in r.message]
            prog(*args())
            assert [r for r in caplog.records if "Compiling" in r.message] == compiled and len(compiled) == 1
    finally:
        jax.config.update("jax_log_compiles", False)


def test_the_compiled_program_of_a_lowering_takes_the_programs_own_arguments(cache):
    """``lower(...).compile()`` of a program read back is called like the program (nested arguments, not the
    module's flat leaves) and gives what tracing gives."""
    import functools

    want = jax.jit(jax.vmap(functools.partial(step, 2.0)))(*args())
    make()(*args())  # the entry on disk
    compiled = make().lower(*args()).compile()
    got = compiled(*args())
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for a, b in zip(leaves(got), leaves(want)):
        np.testing.assert_array_equal(a, b)
    assert compiled.memory_analysis() is not None  # the compiled program's own methods pass through


def test_the_key_follows_what_tracing_depends_on():
    base = program_cache.key_of("p", (2.0,), args())
    assert program_cache.key_of("p", (2.0,), args()) == base  # equal inputs, equal key
    assert program_cache.key_of("q", (2.0,), args()) != base
    assert program_cache.key_of("p", (3.0,), args()) != base  # a static value
    assert program_cache.key_of("p", (2.0,), args(4)) != base  # a shape
    state, x = args()
    assert program_cache.key_of("p", (2.0,), (state, x.astype(jnp.bfloat16))) != base  # a dtype
    assert program_cache.key_of("p", (2.0,), ((state, x),)) != base  # the tree
    with jax.default_matmul_precision("bfloat16"):  # one of JAX's flags
        assert program_cache.key_of("p", (2.0,), args()) != base
    old = segment_kernel.ENABLED
    segment_kernel.ENABLED = not segment_kernel.enabled()  # a kernel's switch, read at trace time
    try:
        assert program_cache.key_of("p", (2.0,), args()) != base
    finally:
        segment_kernel.ENABLED = old
    old = segment_kernel.MAX_CHUNK_BYTES
    segment_kernel.MAX_CHUNK_BYTES = old // 2  # a module constant set at run time
    try:
        assert program_cache.key_of("p", (2.0,), args()) != base
        segment_kernel.MAX_CHUNK_BYTES = object()  # one with no stable text: no key, so no cache
        with pytest.raises(ValueError, match="no stable text"):
            program_cache.key_of("p", (2.0,), args())
    finally:
        segment_kernel.MAX_CHUNK_BYTES = old
    assert program_cache.key_of("p", (2.0,), args()) == base  # set back to its source's value

    def inner(a):
        return lambda: a

    # functions by their name and what they close over, not their address
    assert program_cache.key_of("p", (inner(1),), args()) == program_cache.key_of("p", (inner(1),), args())
    assert program_cache.key_of("p", (inner(1),), args()) != program_cache.key_of("p", (inner(2),), args())
    with pytest.raises(ValueError, match="no stable text"):
        program_cache.key_of("p", (object(),), args())


def test_a_module_constant_set_at_run_time_is_traced_anew(cache, monkeypatch):
    from xsys_jax.system import scheduling

    def scaled(x):
        return x * scheduling.POSE_TRIGGER_SHARE  # read when traced

    x = jnp.ones((3,), jnp.float32)
    share = scheduling.POSE_TRIGGER_SHARE
    np.testing.assert_allclose(np.asarray(program_cache.jit(scaled, "test-share")(x)), share)  # exported
    monkeypatch.setattr(scheduling, "POSE_TRIGGER_SHARE", 4.0 * share)
    np.testing.assert_allclose(np.asarray(program_cache.jit(scaled, "test-share")(x)), 4.0 * share)
    assert len(list(cache.glob("test-share-*.bin"))) == 2  # one program for each value


def test_off_without_the_compilation_cache_and_where_no_key_is_stable(cache, monkeypatch):
    import functools

    monkeypatch.setattr(program_cache, "folder", lambda: None)  # the compilation cache off
    TRACED.clear()
    make()(*args())
    make()(*args())
    assert TRACED == [1, 1] and not cache.exists()  # each Program traces, as jax.jit would
    monkeypatch.setattr(program_cache, "folder", lambda: cache)
    TRACED.clear()
    odd = program_cache.jit(jax.vmap(functools.partial(step, 2.0)), "test-odd", object())
    out = odd(*args())
    assert TRACED == [1] and not cache.exists()
    np.testing.assert_array_equal(leaves(out)[-1], leaves(make()(*args()))[-1])


def test_an_entry_cut_short_is_exported_again(cache):
    first = make()(*args())
    (path,) = cache.glob("test-step-*.bin")
    path.write_bytes(path.read_bytes()[:100])
    TRACED.clear()
    again = make()(*args())
    assert TRACED == [1] and path.stat().st_size > 100  # traced and written anew
    for a, b in zip(leaves(again), leaves(first)):
        np.testing.assert_array_equal(a, b)


def test_the_folder_is_in_the_compilation_caches(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    try:  # nothing compiles in between: JAX's cache takes its folder at the first compilation
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        assert program_cache.folder() == tmp_path / "programs"
        jax.config.update("jax_compilation_cache_dir", None)
        assert program_cache.folder() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_program_that_cannot_be_exported_is_traced_and_not_tried_again(cache, monkeypatch):
    from jax import export

    def host_side(x):  # a host callback: not exportable
        return jax.pure_callback(lambda a: np.asarray(a) * 2.0, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    tries = []
    real_export = export.export
    monkeypatch.setattr(export, "export", lambda *a, **k: tries.append(1) or real_export(*a, **k))
    x = jnp.arange(3.0)
    for _ in range(2):  # the second Program, as in a later process, does not try again
        np.testing.assert_array_equal(np.asarray(program_cache.jit(host_side, "test-callback")(x)), [0.0, 2.0, 4.0])
        assert tries == [1]
    assert len(list(cache.glob("test-callback-*.none"))) == 1 and not list(cache.glob("test-callback-*.bin"))


def test_a_weakly_typed_argument_and_the_strong_result_fed_back_share_one_program(cache, caplog):
    import logging

    state, x = args()
    weak = jnp.broadcast_to(jnp.asarray(0), (3,))  # a Python int's weak type
    assert weak.weak_type
    prog = make()
    TRACED.clear()
    s1, _ = prog(state._replace(step=weak), x)
    assert not s1.step.weak_type and TRACED == [1]
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            s2, _ = prog(s1, x)  # a round fed the last round's state: the same program, compiled already
            assert not [r.getMessage()[:300] for r in caplog.records if "Compiling" in r.message]
    finally:
        jax.config.update("jax_log_compiles", False)
    assert TRACED == [1] and len(list(cache.glob("test-step-*.bin"))) == 1
    np.testing.assert_array_equal(np.asarray(s2.step), [2, 2, 2])


def test_a_folder_that_cannot_be_written_leaves_the_program_traced_in_each_process(tmp_path, monkeypatch):
    import functools

    blocked = tmp_path / "a-file"
    blocked.write_text("")  # a folder under a file cannot be made (as a read-only one cannot, even for root)
    monkeypatch.setattr(program_cache, "folder", lambda: blocked / "programs")
    want = jax.jit(jax.vmap(functools.partial(step, 2.0)))(*args())
    TRACED.clear()
    for _ in range(2):  # the second Program, as in a later process, finds nothing and traces again
        got = make()(*args())
        for a, b in zip(leaves(got), leaves(want)):
            np.testing.assert_array_equal(a, b)
    assert TRACED == [1, 1] and blocked.read_text() == ""
