"""What produced a run: code version, library versions, machine.

Two runs of one command agree bit for bit only on the same code, libraries and
kind of machine (a float-rounding change anywhere moves a training run's
checkpoints, and its early closed-loop scores by many points). `train` writes
`collect()` into the first entry of `log.jsonl` (and again on every resume), so
a checkpoint says which code trained it.
"""

from __future__ import annotations

import importlib.metadata
import pathlib
import platform
import subprocess
import sys
from typing import Any

from carplan_jax import paths

__all__ = ["code_version", "collect", "cpu_features", "cpu_model"]

_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy")
_ROOT = paths.ROOT


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_ROOT), *args],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_version() -> dict[str, Any]:
    """`{'commit': sha | None, 'dirty': bool | None}` of this package's checkout.

    None where the package is not in a git checkout (an installed wheel) or
    git is missing. `dirty`: tracked files differ from the commit.
    """
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def cpu_model() -> str:
    """The CPU's model name (`/proc/cpuinfo`), else what `platform` knows."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# Instruction sets that change how XLA:CPU vectorises (and so rounds) a program;
# one "AMD EPYC" model name covers hosts with and without AVX-512.
_ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16")


def cpu_features() -> list[str]:
    """Which of `_ISA_FLAGS` the CPU has (`/proc/cpuinfo`; empty where unknown)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return [f for f in _ISA_FLAGS if f in flags]
    except OSError:
        pass
    return []


def collect() -> dict[str, Any]:
    """The provenance record of this process (JSON-serialisable)."""
    import jax  # noqa: PLC0415

    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    devices = jax.devices()
    return {
        **code_version(),
        "versions": {"python": sys.version.split()[0], **versions},
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_features": cpu_features(),
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind if devices else None,
        "device_count": jax.device_count(),
        "process_count": jax.process_count(),
    }
