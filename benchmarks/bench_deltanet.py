"""Delta-rule operators: recurrent (lax.scan) vs chunkwise form, forward and forward+backward.

Prints a Markdown table (device in the header) of median wall time and compiled peak memory, and
writes it to --out. Optionally times fla's Triton `chunk_delta_rule` at the same shapes (--fla).

    python benchmarks/bench_deltanet.py --size tiny                 # CPU check, well under a minute
    python benchmarks/bench_deltanet.py --size full --out docs/bench_deltanet.md [--fla] [--profile]

Peak memory is XLA's own account of the compiled program (arguments + outputs + temporaries,
from `Compiled.memory_analysis()`); the recurrent form's backward holds one K x V state per token,
the chunk form's one per chunk.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import os
import statistics
import sys
import time
from pathlib import Path

# fla (torch) shares the GPU: JAX must not grab 75% of it up front. fla runs first, then frees.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from benchmarks.profile_kernels import top_kernels  # noqa: E402
from lf2wb_jax.jax_setup import enable_compilation_cache, set_matmul_precision  # noqa: E402
from networks import _chunk  # noqa: E402
from networks import deltanet as dn  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Shape:
    name: str
    b: int
    t: int
    h: int
    k: int
    v: int


SHAPES = {
    "full": [
        Shape("RL", 4096, 320, 4, 32, 32),
        Shape("RL wide", 4096, 320, 2, 64, 64),
        # The recurrence's fwd+bwd keeps every per-token K x V state: at B = 4096 it does not fit
        # an 80 GB card, so the speed-up is measured at a quarter of the batch.
        Shape("RL B/4", 1024, 320, 4, 32, 32),
        Shape("RL wide B/4", 1024, 320, 2, 64, 64),
        Shape("long", 8, 4096, 8, 64, 64),
    ],
    "tiny": [
        Shape("RL", 8, 40, 4, 32, 32),
        Shape("long", 1, 256, 2, 64, 64),
    ],
}
RULES = {
    "delta": (dn.delta_rule_recurrent, dn.delta_rule_chunk),
    "gated": (dn.gated_delta_rule_recurrent, dn.gated_delta_rule_chunk),
    "linear": (dn.linear_attention_recurrent, dn.linear_attention_chunk),
}


def make_inputs(shape: Shape, rule: str, dtype: jnp.dtype, seed: int = 0) -> dict:
    """Inputs as the layer makes them: L2-normalised q, k; sigmoid beta; log_alpha in (-1, 0)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 6)
    b, t, h, dk, dv = shape.b, shape.t, shape.h, shape.k, shape.v
    unit = lambda x: x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    inputs = {
        "q": unit(jax.random.normal(keys[0], (b, t, h, dk))).astype(dtype),
        "k": unit(jax.random.normal(keys[1], (b, t, h, dk))).astype(dtype),
        "v": jax.random.normal(keys[2], (b, t, h, dv)).astype(dtype),
        "initial_state": jax.random.normal(keys[5], (b, h, dk, dv), jnp.float32),
    }
    if rule != "linear":
        inputs["beta"] = jax.nn.sigmoid(jax.random.normal(keys[3], (b, t, h))).astype(dtype)
    if rule == "gated":
        inputs["log_alpha"] = -jax.random.uniform(keys[4], (b, t, h)).astype(dtype)
    return inputs


def make_fns(rule: str, chunk_size: int | None, unroll: bool | None = None):
    """(forward, forward+backward) as functions of the input dict (resets: none).

    unroll: the chunk form's scan over chunks (None: the library's default; False/True force it).
    """
    recurrent, chunk = RULES[rule]
    if chunk_size is None:
        op = recurrent
    elif unroll is None:
        op = functools.partial(chunk, chunk_size=chunk_size)
    else:

        def op(q, k, v, initial_state, beta=None, log_alpha=None):
            args = dn._prepare(q, k, v, beta, log_alpha, initial_state, None)
            return _chunk.chunk_rule(*args, chunk_size=chunk_size, out_dtype=v.dtype, unroll=unroll)

    def forward(inp):
        return op(**inp)

    def loss(inp):
        o, s = op(**inp)
        return jnp.sum(o.astype(jnp.float32)) + jnp.sum(s)

    return jax.jit(forward), jax.jit(jax.grad(loss))


def time_compiled(fn, inputs, reps: int) -> tuple[float, float]:
    """(median milliseconds per call, peak bytes of the compiled program)."""
    compiled = fn.lower(inputs).compile()
    mem = compiled.memory_analysis()
    peak = float("nan")
    if mem is not None:
        peak = (
            mem.argument_size_in_bytes
            + mem.output_size_in_bytes
            + mem.temp_size_in_bytes
            - mem.alias_size_in_bytes
        )
    jax.block_until_ready(compiled(inputs))  # warm-up (allocations, autotuning)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        jax.block_until_ready(compiled(inputs))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), peak


def measure(fn, inputs, reps: int) -> tuple[str, str]:
    try:
        ms, peak = time_compiled(fn, inputs, reps)
    except Exception as err:  # noqa: BLE001 (an OOM at full size is a result, not a crash)
        text = str(err)
        tag = "OOM" if "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower() else "error"
        print(f"  {tag}: {text.splitlines()[0][:200]}", file=sys.stderr)
        return tag, tag
    return f"{ms:.2f}", f"{peak / 2**20:.1f}"


# ----------------------------------------------------------------------------------------------
# fla (PyTorch/Triton) reference point
# ----------------------------------------------------------------------------------------------


def fla_timer():
    """A function shape -> (fwd ms, fwd+bwd ms) timing fla's chunk_delta_rule, or a reason why not."""
    try:
        import torch
        from fla.ops.delta_rule import chunk_delta_rule
    except Exception as err:  # noqa: BLE001
        return None, f"fla unavailable ({type(err).__name__}: {err})"
    if not torch.cuda.is_available():
        return None, "fla unavailable (no CUDA device for torch)"
    params = inspect.signature(chunk_delta_rule).parameters

    def run(shape: Shape, dtype: str, reps: int) -> tuple[float, float]:
        tdtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
        gen = torch.Generator(device="cuda").manual_seed(0)
        dims = (shape.b, shape.t, shape.h)
        rand = lambda *s: torch.randn(*s, device="cuda", generator=gen)
        q = torch.nn.functional.normalize(rand(*dims, shape.k), dim=-1).to(tdtype)
        k = torch.nn.functional.normalize(rand(*dims, shape.k), dim=-1).to(tdtype)
        v = rand(*dims, shape.v).to(tdtype)
        beta = torch.sigmoid(rand(*dims)).to(tdtype)
        h0 = rand(shape.b, shape.h, shape.k, shape.v)
        leaves = [q, k, v, beta, h0]
        kw = {"scale": 1.0, "initial_state": h0, "output_final_state": True}
        if "head_first" in params:  # older fla defaults to [B, H, T, K]
            kw["head_first"] = False

        def fwd():
            return chunk_delta_rule(q, k, v, beta, **kw)

        def fwd_bwd():
            o, s = chunk_delta_rule(q, k, v, beta, **kw)
            (o.float().sum() + s.sum()).backward()

        def timed(fn, grad: bool) -> float:
            for x in leaves:
                x.requires_grad_(grad)
            for _ in range(3):
                fn()
            torch.cuda.synchronize()
            times = []
            for _ in range(reps):
                start, end = (
                    torch.cuda.Event(enable_timing=True),
                    torch.cuda.Event(enable_timing=True),
                )
                start.record()
                fn()
                end.record()
                torch.cuda.synchronize()
                times.append(start.elapsed_time(end))
            return statistics.median(times)

        with torch.no_grad():
            t_fwd = timed(fwd, grad=False)
        return t_fwd, timed(fwd_bwd, grad=True)

    def run_and_release(shape: Shape, dtype: str, reps: int) -> tuple[float, float]:
        try:
            return run(shape, dtype, reps)
        finally:
            torch.cuda.empty_cache()  # hand torch's cached memory back before JAX runs

    return run_and_release, None


# ----------------------------------------------------------------------------------------------


def _is_number(x: object) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    parser.add_argument("--rule", choices=tuple(RULES), default="delta")
    parser.add_argument(
        "--chunks",
        default=None,
        help="chunk sizes, comma separated (default: tiny 32, full 16,32,64)",
    )
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument(
        "--precision",
        default="highest",
        help="jax_default_matmul_precision ('highest': true fp32, as the tests; 'default': TF32 on "
        "GPU, what train.py runs)",
    )
    parser.add_argument("--reps", type=int, default=None)
    parser.add_argument("--fla", action="store_true", help="also time fla's chunk_delta_rule")
    parser.add_argument("--shapes", default=None, help="only these shape names, comma separated")
    parser.add_argument(
        "--compare-unroll",
        action="store_true",
        help="time each chunk size with the scan over chunks rolled and unrolled (not the default)",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="append each shape's top GPU kernels of the chunk (C=32) form's fwd+bwd",
    )
    args = parser.parse_args()

    enable_compilation_cache()
    set_matmul_precision(args.precision)
    reps = args.reps or (3 if args.size == "tiny" else 10)
    chunks = args.chunks or ("32" if args.size == "tiny" else "16,32,64")
    chunks = [int(c) for c in chunks.split(",") if c]
    dtype = jnp.dtype(args.dtype)
    fla_run, fla_note = fla_timer() if args.fla else (None, None)
    if fla_run is not None and args.rule != "delta":
        fla_run, fla_note = None, "fla column skipped (only the delta rule is compared)"

    device = jax.devices()[0]
    header = [
        f"### {args.rule} rule operators on {device.device_kind} ({device.platform}), "
        f"{args.dtype} inputs, matmul precision '{args.precision}', jax {jax.__version__}",
        "",
        f"Median of {reps} calls; peak = XLA's compiled memory (args + outputs + temporaries). "
        "Speed-up = recurrent fwd+bwd time / this row's"
        + ("; fla fwd+bwd / this > 1: this row is faster than fla." if fla_run else "."),
        "",
    ]
    cols = ["shape (B, T, H, K=V)", "form", "fwd ms", "fwd+bwd ms", "peak fwd MiB"]
    cols += ["peak fwd+bwd MiB", "speed-up fwd+bwd"]
    if fla_run is not None:
        cols.append("fla fwd+bwd / this")
    rows = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    ratio = lambda a, b: f"{float(a) / float(b):.2f}x" if _is_number(a) and _is_number(b) else "n/a"
    fla_times = {}
    profiles: list[str] = []
    shapes = SHAPES[args.size]
    if args.shapes is not None:
        wanted = {name.strip() for name in args.shapes.split(",")}
        unknown = wanted - {shape.name for shape in shapes}
        if unknown:
            parser.error(f"--shapes: unknown {sorted(unknown)}; known {[x.name for x in shapes]}")
        shapes = [shape for shape in shapes if shape.name in wanted]
    for shape in shapes if fla_run is not None else ():
        print(f"{shape.name}: fla ...", file=sys.stderr, flush=True)
        try:
            fla_times[shape.name] = fla_run(shape, args.dtype, reps)
        except Exception as err:  # noqa: BLE001
            print(f"  fla failed at {shape}: {err}", file=sys.stderr)
    for shape in shapes:
        inputs = make_inputs(shape, args.rule, dtype)
        label = f"{shape.name} ({shape.b}, {shape.t}, {shape.h}, {shape.k})"
        results = []
        forms = [(None, None)] + [(c, None) for c in chunks]
        if args.compare_unroll:  # both scans, explicitly (unrolled only up to 64 chunks)
            forms = [(None, None)] + [
                (c, u) for c in chunks for u in (False, True) if not u or shape.t <= 64 * c
            ]
        for chunk_size, unroll in forms:
            form = "recurrent (lax.scan)" if chunk_size is None else f"chunk C={chunk_size}"
            if unroll is not None:
                form += ", chunk scan " + ("unrolled" if unroll else "rolled")
            print(f"{label}: {form} ...", file=sys.stderr, flush=True)
            fwd, fwd_bwd = make_fns(args.rule, chunk_size, unroll)
            results.append([form, *measure(fwd, inputs, reps), *measure(fwd_bwd, inputs, reps)])
        if args.profile:
            _, fwd_bwd = make_fns(args.rule, 32)
            profiles.append(f"\n#### {label}: chunk C=32 fwd+bwd kernels\n\n")
            try:
                profiles.append(top_kernels(fwd_bwd.lower(inputs).compile(), (inputs,), reps=3))
            except Exception as err:  # noqa: BLE001 (an OOM here must not lose the table)
                profiles.append(f"(profile failed: {str(err).splitlines()[0][:200]})\n")
        fla_bwd = None
        if shape.name in fla_times:
            t_fwd, fla_bwd = fla_times[shape.name]
            results.append(["fla chunk_delta_rule", f"{t_fwd:.2f}", "", f"{fla_bwd:.2f}", ""])
        base = results[0][3]
        for form, t_fwd, m_fwd, t_bwd, m_bwd in results:
            row = [label, form, t_fwd, t_bwd, m_fwd, m_bwd, ratio(base, t_bwd)]
            if fla_run is not None:
                row.append(ratio(fla_bwd, t_bwd) if fla_bwd is not None else "n/a")
            rows.append("| " + " | ".join(row) + " |")
    footer = [""] + ([f"Note: {fla_note}."] if fla_note else [])
    table = "\n".join(header + rows + footer) + "\n" + "".join(profiles)
    emit(table, args.out)


if __name__ == "__main__":
    main()
