"""Importing mjxlab picks XLA:CPU's own kernels over YNNPACK fusions, unless the user chose (docs/performance.md)."""

from __future__ import annotations

import os

import pytest

import mjxlab

FLAG = "--xla_cpu_experimental_ynn_fusion_type="


@pytest.mark.parametrize("before, opt_out, after", [
    (None, None, FLAG),
    ("--xla_force_host_platform_device_count=4", None, "--xla_force_host_platform_device_count=4 " + FLAG),
    ("--xla_cpu_experimental_ynn_fusion_type=dot", None, "--xla_cpu_experimental_ynn_fusion_type=dot"),  # the user's choice stays
    (None, "0", None),  # MJXLAB_XLA_DEFAULTS=0: XLA_FLAGS untouched
])
def test_the_ynn_flag_is_added_once_and_never_over_the_users_choice(monkeypatch, before, opt_out, after):
    for name, value in (("XLA_FLAGS", before), ("MJXLAB_XLA_DEFAULTS", opt_out)):
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, value)
    mjxlab._plain_xla_kernels_on_cpu()
    mjxlab._plain_xla_kernels_on_cpu()  # idempotent
    assert os.environ.get("XLA_FLAGS") == after


def test_a_closed_over_array_is_passed_to_the_program_not_embedded_in_it():
    import jax
    import jax.numpy as jnp
    import numpy as np

    table = jnp.asarray(np.arange(250_000, dtype=np.float32))  # 1 MB, like an env's textures
    lowered = jax.jit(lambda i: table[i] * 2.0).lower(3)
    assert len(lowered.as_text()) < 100_000  # embedded, its 1 MB would be in the module's text
    assert float(jax.jit(lambda i: table[i] * 2.0)(3)) == 6.0


def test_the_users_choice_of_constant_handling_stays(monkeypatch):
    monkeypatch.setenv("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "0")
    mjxlab._constants_as_arguments()
    assert os.environ["JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"] == "0"


CHOLESKY = """
import numpy as np, mjxlab, jax, jax.numpy as jnp
a = np.random.default_rng(0).normal(size=(16, 48, 48)).astype(np.float32)
a = a @ a.transpose(0, 2, 1) + 48 * np.eye(48, dtype=np.float32)
f = jax.jit(jnp.linalg.cholesky)
print("lapack" if "potrf" in f.lower(a).compile().as_text() else "xla")
print(float(np.abs(np.asarray(f(a)) - np.linalg.cholesky(a.astype(np.float64))).max()))
"""


@pytest.mark.parametrize("choice", [None, "xla", "cuSolver"])
def test_the_cpu_cholesky_is_lapack_unless_xla_is_asked_for(choice):
    """MJXLAB_CPU_CHOLESKY=xla: the way round jaxlib 0.10's LAPACK Cholesky hang on 2 cores."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MJXLAB_CPU_CHOLESKY"}
    if choice:
        env["MJXLAB_CPU_CHOLESKY"] = choice
    out = subprocess.run([sys.executable, "-c", CHOLESKY], env={**env, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True)
    if choice == "cuSolver":
        assert out.returncode != 0 and "MJXLAB_CPU_CHOLESKY='cuSolver': use 'lapack' (the default) or 'xla'" in out.stderr
        return
    assert out.returncode == 0, out.stderr
    kernel, error = out.stdout.split()
    assert kernel == (choice or "lapack")
    assert float(error) < 1e-3  # the same factor either way
