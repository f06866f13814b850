"""mjxlab: massively parallel robot learning on JAX/MJX, ending on real robots."""

import os as _os
import sys as _sys
from importlib import metadata as _metadata

__version__ = "0.1.0"

# jaxlib versions whose XLA knows the flag below (an unknown flag in XLA_FLAGS aborts the process)
_YNN_FLAG_JAXLIB = ((0, 10), (0, 11))


def _plain_xla_kernels_on_cpu() -> None:
    """Keep XLA:CPU's own kernels instead of its experimental YNNPACK fusions.

    XLA:CPU hands fused dot + reduce subgraphs (e.g. a pooled frame into a small MLP) to YNNPACK,
    which ran the quick lane preset's policy 5x and its PPO update 1.6x slower than XLA's own
    kernels on 2 cores (docs/performance.md). This sets `--xla_cpu_experimental_ynn_fusion_type=`
    (none) unless XLA_FLAGS already names it (set it yourself to choose) or MJXLAB_XLA_DEFAULTS=0.
    It takes effect if it runs before JAX creates its CPU backend, as importing mjxlab first does.
    The flag only concerns the CPU backend.
    """
    flags = _os.environ.get("XLA_FLAGS", "")
    if "ynn_fusion_type" in flags or _os.environ.get("MJXLAB_XLA_DEFAULTS", "1") == "0":
        return
    try:
        major_minor = tuple(int(p) for p in _metadata.version("jaxlib").split(".")[:2])
    except (_metadata.PackageNotFoundError, ValueError):
        return
    if major_minor in _YNN_FLAG_JAXLIB:
        _os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_experimental_ynn_fusion_type=".strip()


def _constants_as_arguments() -> None:
    """Pass the device arrays a program closes over to it as arguments instead of embedding them.

    An env keeps its assets as attributes (the lane env's course textures, ~23 MB a course), so
    every jitted program that steps it closes over them. JAX embeds such constants in the compiled
    program by default: with 256 courses that was 6.1 GB of HLO, and the GPU compile of the PPO
    sweep never finished inside a 10-minute call (2026-12-24). `jax_use_simplified_jaxpr_constants`
    (JAX's coming default) hoists them as arguments. Set here unless the user set
    JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS or MJXLAB_XLA_DEFAULTS=0.
    """
    name = "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"
    if name in _os.environ or _os.environ.get("MJXLAB_XLA_DEFAULTS", "1") == "0":
        return
    _os.environ[name] = "1"  # read when jax is imported
    if "jax" in _sys.modules:  # imported before mjxlab: its config has read the variable already
        try:
            _sys.modules["jax"].config.update(name.lower(), True)
        except AttributeError:  # a jax without the option embeds constants, as before
            pass


def _xla_cholesky_on_cpu() -> None:
    """MJXLAB_CPU_CHOLESKY=xla: XLA's own Cholesky on the CPU instead of LAPACK's potrf.

    Why: jaxlib 0.10's batched LAPACK Cholesky splits its batch over XLA's CPU thread pool and
    waits for the parts from a thread of that same pool. Two such factorisations at once on a
    2-core machine (a pool of two) wait for each other forever: seen as a silent hang of the
    tabletop settle (MJX's solver factorises a 48x48 matrix per scene of 8 objects) at 16 scenes
    a batch, 2 runs of 7 (the whole labeller: 6 of 6). jaxlib 0.11 is said to run the batch
    inline. XLA's kernel never waits on the pool; it made that settle 2-3x slower on 2 cores,
    which is why it is not the default (docs/performance.md).
    """
    choice = _os.environ.get("MJXLAB_CPU_CHOLESKY", "lapack")
    if choice == "lapack":
        return
    if choice != "xla":
        raise ValueError(f"MJXLAB_CPU_CHOLESKY={choice!r}: use 'lapack' (the default) or 'xla'")
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg
        mlir.register_lowering(linalg.cholesky_p, linalg._cholesky_lowering, platform="cpu")
    except (ImportError, AttributeError) as e:
        raise RuntimeError(f"MJXLAB_CPU_CHOLESKY=xla: this jax ({e}) does not expose its Cholesky lowering; "
                           "unset the variable (jaxlib >= 0.11 does not need it)") from e


_plain_xla_kernels_on_cpu()
_constants_as_arguments()
_xla_cholesky_on_cpu()
