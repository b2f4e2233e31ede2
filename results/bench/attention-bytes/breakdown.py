"""Where the attention predictor's bytes go: the shipped Informer's forward pass for a batch of windows,
compiled on this machine, its FLOPs and bytes per window by XLA's cost analysis, and the bytes of the
compiled program's top-level instructions (each one's operands and result) summed by kind.

    python results/bench/attention-bytes/breakdown.py [BATCH]   (default 64)

Writes ``$OUT/breakdown-<platform>.json`` with the command, device and date where ``OUT`` is set."""

import collections
import os
import re
import sys
from importlib import resources

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from micro_common import save, timed_calls  # noqa: E402

from xsys_jax.predictor import informer  # noqa: E402
from xsys_jax.predictor.load import DEFAULT_CHECKPOINT  # noqa: E402

_BYTES = {"f64": 8, "s64": 8, "u64": 8, "f32": 4, "s32": 4, "u32": 4, "bf16": 2, "f16": 2, "pred": 1, "s8": 1, "u8": 1}
_ARRAY = re.compile(r"\b(" + "|".join(_BYTES) + r")\[([0-9,]*)\]")
_LINE = re.compile(r"(?:ROOT )?%?([\w.\-]+) = (.*?) ([a-z][\w\-]*)\((.*?)\)(?:,|$)")
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}


def shape_bytes(text: str) -> int:
    """The bytes of every array shape written in ``text`` (``f32[64,200]`` and the like, tuples summed)."""
    total = 0
    for dtype, dims in _ARRAY.findall(text):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * _BYTES[dtype]
    return total


def entry_instructions(hlo: str) -> list[tuple[str, str, int]]:
    """``(name, opcode, bytes)`` of the entry computation's instructions that move data: the result's
    bytes plus each operand's (parameters, constants, tuples and bitcasts move nothing of their own)."""
    body = re.search(r"\nENTRY [^\n]*\{\n(.*?)\n\}", hlo, re.S).group(1)
    sizes, out = {}, []
    for line in body.splitlines():
        m = _LINE.match(line.strip())
        if not m:
            continue
        name, shape, op, args = m.groups()
        sizes[name] = shape_bytes(shape)
        if op not in _FREE:
            out.append((name, op, sizes[name] + sum(sizes.get(a, 0) for a in re.findall(r"%([\w.\-]+)", args))))
    return out


def kind(name: str) -> str:
    """An instruction's kind: its name less XLA's numbering (``transpose_copy_fusion.24`` -> ``transpose_copy_fusion``)."""
    return re.sub(r"[._]\d+$", "", name)


def main(argv) -> None:
    batch = int(argv[0]) if argv else 64
    params, mcfg, norm, _ = informer.load(str(resources.files("xsys_jax").joinpath(DEFAULT_CHECKPOINT)))
    x = 0.1 * jax.random.normal(jax.random.key(0), (batch, mcfg.w_p, mcfg.num_joints))
    fn = jax.jit(lambda p, n, w: informer.apply(p, mcfg, n, w))
    compiled = fn.lower(params, norm, x).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    times = timed_calls(lambda: fn(params, norm, x), 12)[2:]
    rows = entry_instructions(compiled.as_text())
    kinds = collections.Counter()
    for name, _, b in rows:
        kinds[kind(name)] += b
    total = sum(kinds.values())
    largest = max(b for _, _, b in rows)
    print(f"{batch} windows of {mcfg.w_p} slots: {ca['flops'] / batch:.3g} FLOP and {ca['bytes accessed'] / batch:.3g} B "
          f"a window (XLA's cost analysis); {len(rows)} top-level instructions move {total / batch:.3g} B a window, "
          f"the largest {largest / batch / 1e3:.0f} KB; median call {sorted(times)[len(times) // 2] * 1e3:.1f} ms")
    for k, b in kinds.most_common(12):
        print(f"  {b / batch / 1e3:8.1f} KB  {100 * b / total:5.1f} %  {k}")
    save(__file__, argv, f"breakdown-{jax.default_backend()}.json", batch=batch, model=str(mcfg),
         flops_per_window=ca["flops"] / batch, bytes_per_window=ca["bytes accessed"] / batch,
         instructions=len(rows), instruction_bytes_per_window=total / batch, largest_instruction_bytes=largest / batch,
         call_s=times, bytes_by_kind={k: b / batch for k, b in kinds.most_common()})


if __name__ == "__main__":
    main(sys.argv[1:])
