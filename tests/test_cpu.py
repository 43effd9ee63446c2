"""CPU placement: pinning restricts the affinity, and refuses once JAX's backend runs."""

import os
import subprocess
import sys

import jax.numpy as jnp
import pytest

from mreg import cpu


def test_pin_in_a_fresh_process_restricts_the_affinity_and_sizes_xla():
    code = ("from mreg.cpu import pin_to_cpus, allowed_cpus; import os; first = allowed_cpus()[0]; "
            "chosen = pin_to_cpus(1); assert chosen == [first] and os.sched_getaffinity(0) == {first}; "
            "import jax.numpy as jnp; print(float(jnp.arange(4.0).sum()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "6.0"


def test_pin_refuses_bad_counts_and_a_running_backend():
    jnp.zeros(1).block_until_ready()  # this process's backend is up
    with pytest.raises(cpu.CPUPlacementError, match="cannot pin"):
        cpu.pin_to_cpus(len(cpu.allowed_cpus()) + 1, check_jax=False)
    with pytest.raises(cpu.CPUPlacementError, match="cannot pin"):
        cpu.pin_to_cpus(1, check_jax=False, start=len(cpu.allowed_cpus()))
    with pytest.raises(cpu.CPUPlacementError, match="already running"):
        cpu.pin_to_cpus(1)
    assert set(cpu.allowed_cpus()) == os.sched_getaffinity(0)  # nothing was changed
