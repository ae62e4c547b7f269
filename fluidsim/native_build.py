"""Build a C source into a shared library once, cached by content, with the system C compiler.

Used by `fluidsim.cpu_pool` and `tfn.native`. The compiler is `cc` (override with $CC); the library
is written to `<cache>/<name>_<hash>.so`, where the hash covers the source and the compile flags, so
an edited source or another flag set builds anew and a cached build is never stale. The build runs
in a temporary directory and is moved into place atomically (two processes building at once both
succeed). Returns None, with the compiler's message in `last_error`, when no variant compiles.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile

last_error: str = ""


def cache_dir(env_var: str, name: str) -> str:
    """$env_var if set, else ~/.cache/<name>."""
    return os.environ.get(env_var) or os.path.join(os.path.expanduser("~"), ".cache", name)


def build_shared_library(name: str, source: str, cache: str, flag_variants: list[list[str]],
                         libraries: tuple[str, ...] = ()) -> str | None:
    """Path of the compiled library of `source` (C text): the first of `flag_variants` that
    compiles, the cached build if there is one."""
    global last_error
    tag = hashlib.sha1((source + repr(flag_variants) + repr(libraries)).encode()).hexdigest()[:12]
    lib_path = os.path.join(cache, f"{name}_{tag}.so")
    if os.path.isfile(lib_path):
        return lib_path
    cc = os.environ.get("CC", "cc")
    try:
        os.makedirs(cache, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            src = os.path.join(tmp, f"{name}.c")
            with open(src, "w") as f:
                f.write(source)
            out = os.path.join(tmp, f"{name}.so")
            for flags in flag_variants:
                cmd = [cc, *flags, "-fPIC", "-shared", src, "-o", out, *(f"-l{lib}" for lib in libraries)]
                done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
                if done.returncode == 0:
                    os.replace(out, lib_path)
                    return lib_path
                last_error = f"{' '.join(cmd)}: {done.stderr.strip()[-500:]}"
    except (OSError, subprocess.SubprocessError) as exc:
        last_error = f"{cc}: {exc}"
    return None
