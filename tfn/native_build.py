"""Build a C source into a shared library once per processor, cached, with the system C compiler.

The compiler is `cc` (override with $CC). A library is cached as `<cache>/<name>_<key>.so`, where
the key covers the source, the compile flags, the compiler's version, the instruction-set macros
those flags define on this machine (`cc <flags> -dM -E`: `-march=native` differs from CPU to CPU)
and the CPU's feature flags. So an edited source, another compiler or another processor builds
anew, and a home directory shared by machines with different CPUs never hands one of them code
with instructions it lacks.

The key is compiled into the library as a marker string; a cached file is loaded only if its
bytes carry the marker of the key that names it (a truncated, foreign or stale file is rebuilt,
never loaded). The build runs in a temporary directory and is moved into place atomically (two
processes building at once both succeed). Returns None, with the compiler's message in
`last_error`, when no flag variant compiles.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile

from . import hardware

last_error: str = ""
MARKER = b"tfn-build-key:"


def cache_dir(env_var: str, name: str) -> str:
    """$env_var if set, else ~/.cache/<name>."""
    return os.environ.get(env_var) or os.path.join(os.path.expanduser("~"), ".cache", name)


def _compiler() -> str:
    return os.environ.get("CC", "cc")


def _target_description(flags: list[str]) -> str | None:
    """The compiler's version and the macros `flags` define (the instruction sets the code may
    use), or None when the compiler rejects the flags."""
    cc = _compiler()
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        macros = subprocess.run([cc, *flags, "-dM", "-E", "-x", "c", os.devnull], capture_output=True,
                                text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    if version.returncode != 0 or macros.returncode != 0:
        return None
    return version.stdout.split("\n", 1)[0] + "\n" + "\n".join(sorted(macros.stdout.splitlines()))


def build_key(source: str, flags: list[str], libraries: tuple[str, ...] = ()) -> str | None:
    """The cache key of `source` built with `flags` for this machine (None: flags rejected)."""
    target = _target_description(flags)
    if target is None:
        return None
    text = "\0".join([source, repr(flags), repr(libraries), target, " ".join(sorted(hardware.cpu_flags()))])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def carries_key(path: str, key: str) -> bool:
    """Whether the file at `path` holds the marker of `key` (False if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            return MARKER + key.encode() in f.read()
    except OSError:
        return False


def build_shared_library(name: str, source: str, cache: str, flag_variants: list[list[str]],
                         libraries: tuple[str, ...] = ()) -> str | None:
    """Path of the compiled library of `source` (C text) for this machine: the first of
    `flag_variants` that the compiler accepts and that compiles; the cached build if a valid one
    exists. The source is compiled with `-DTFN_BUILD_KEY="<key>"` and must embed the marker, e.g.
    `const char tfn_build_key[] = "tfn-build-key:" TFN_BUILD_KEY;`."""
    global last_error
    cc = _compiler()
    last_error = ""
    for flags in flag_variants:
        key = build_key(source, flags, libraries)
        if key is None:
            last_error = f"{cc} rejects {' '.join(flags)} (or cannot be run)"
            continue
        lib_path = os.path.join(cache, f"{name}_{key}.so")
        if carries_key(lib_path, key):
            return lib_path
        try:
            os.makedirs(cache, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                src = os.path.join(tmp, f"{name}.c")
                with open(src, "w") as f:
                    f.write(source)
                out = os.path.join(tmp, f"{name}.so")
                cmd = [cc, *flags, f'-DTFN_BUILD_KEY="{key}"', "-fPIC", "-shared", src, "-o", out,
                       *(f"-l{lib}" for lib in libraries)]
                done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
                if done.returncode == 0 and carries_key(out, key):
                    os.replace(out, lib_path)
                    return lib_path
                last_error = f"{' '.join(cmd)}: {done.stderr.strip()[-500:] or 'no build key in the library'}"
        except (OSError, subprocess.SubprocessError) as exc:
            last_error = f"{cc}: {exc}"
    return None
