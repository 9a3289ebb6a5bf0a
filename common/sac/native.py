"""Build and load the ``fast_impl: cpp`` update: :mod:`common.sac.native_src` compiled against this torch.

:func:`load` compiles the C++ source with the system's C++ compiler into a shared library (20-60 s on
2 cores, once: the library is cached, keyed by the source, the torch version, the compiler and the CPU
(it is built with ``-march=native``), in ``$ARL_NATIVE_CACHE`` or ``~/.cache/arl/native``), loads it
with ``torch.ops.load_library`` and returns ``torch.ops.arl_sac.sac_steps``. ``python -m
common.sac.native`` builds it ahead of time (at install).
Where it cannot be built -- no compiler, as in the Docker learner image, or a failed build -- :func:`load`
raises :class:`NativeUnavailableError` and the agent falls back to the TorchScript update (``fast_impl:
script``, the same updates to float rounding), saying so once per process in a warning.

It is built the way ``torch.utils.cpp_extension`` builds (the same include paths, libraries and C++ ABI
flag) but without ninja or pybind11: the op is registered with ``TORCH_LIBRARY``, so only ATen's headers
are needed.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import torch

from common.sac.native_src import SOURCE

_LOCK = threading.Lock()
_LOADED: list[Any] = []
_FAILED: list[str] = []


class NativeUnavailableError(RuntimeError):
    """The C++ update cannot be built or loaded here (the message says why)."""


def compiler() -> str | None:
    """The C++ compiler to use: ``$CXX`` if set, else the first of c++, g++, clang++ on the PATH."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_flags() -> str:
    """This machine's CPU model and instruction-set flags (part of the cache key: the library is built
    with ``-march=native``)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    keep = [line for line in text.splitlines() if line.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(keep)))


def _flags() -> list[str]:
    from torch.utils import cpp_extension

    includes = [f"-I{p}" for p in cpp_extension.include_paths()]
    libs = [f"-L{p}" for p in cpp_extension.library_paths()]
    rpath = [f"-Wl,-rpath,{p}" for p in cpp_extension.library_paths()]
    abi = f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"
    # x86: let the loops use 512-bit vectors where the CPU has them (gcc and clang default to 256)
    wide = ["-mprefer-vector-width=512"] if platform.machine().lower() in ("x86_64", "amd64") else []
    return [
        "-O3", "-march=native", *wide, "-fno-math-errno", "-std=c++20", "-shared", "-fPIC", "-DNDEBUG", abi,
        *includes, *libs, *rpath, "-lc10", "-ltorch_cpu",
    ]  # fmt: skip


def library_path(cxx: str) -> Path:
    """Where the library for this source, torch and compiler lives (built or not)."""
    parts = [SOURCE, torch.__version__, cxx, sys.platform, _cpu_flags(), *_flags()]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()
    root = Path(os.environ.get("ARL_NATIVE_CACHE") or Path.home() / ".cache" / "arl" / "native")
    return root / key[:16] / "libarl_sac.so"


def build(verbose: bool = False) -> Path:
    """Compile the library unless it is cached; returns its path. Safe against concurrent builders."""
    cxx = compiler()
    if cxx is None:
        raise NativeUnavailableError("no C++ compiler (c++, g++ or clang++; or $CXX) on this machine")
    path = library_path(cxx)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / "build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be building the same library
        if path.exists():
            return path
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            src = Path(tmp) / "arl_sac.cpp"
            src.write_text(SOURCE)
            out = Path(tmp) / path.name
            cmd = [cxx, str(src), "-o", str(out), *_flags()]
            if verbose:
                print(" ".join(cmd), flush=True)
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                lines = (proc.stderr or proc.stdout).strip().splitlines()
                errors = [line for line in lines if "error" in line][:5]  # the first errors say most
                tail = "\n".join(errors or lines[-20:])
                raise NativeUnavailableError(f"building the C++ update failed ({cxx}):\n{tail}")
            os.replace(out, path)  # atomic: readers see the whole library or none
    return path


def load() -> Any:
    """``torch.ops.arl_sac.sac_steps``, building the library first if needed (once per process)."""
    with _LOCK:
        if _LOADED:
            return _LOADED[0]
        if _FAILED:
            raise NativeUnavailableError(_FAILED[0])
        try:
            torch.ops.load_library(str(build()))
            op = torch.ops.arl_sac.sac_steps
        except NativeUnavailableError as exc:
            _FAILED.append(str(exc))
            raise
        except (OSError, RuntimeError, AttributeError) as exc:
            _FAILED.append(f"loading the C++ update failed: {exc}")
            raise NativeUnavailableError(_FAILED[0]) from exc
        _LOADED.append(op)
        return op


if __name__ == "__main__":
    print(build(verbose=True))
