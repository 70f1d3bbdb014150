"""The window rasteriser compiled from C++ on first use: the fast CPU path of ``ptl_core.splat.raster``.

``csrc/window_splat.cpp`` computes exactly what ``rasterize_windows`` does (same windows, same float32
``q`` and cut, see its header) with a hand-written forward and backward, but visits only the pixels near
each Gaussian's 3-sigma ellipse rather than the whole square of its size bin, and without PyTorch's
per-op overhead. It is a plain C ABI shared library (no torch or Python headers), built once with the
system C++ compiler (``g++``; ``$PTL_CXX`` overrides it) and cached in ``$PTL_CACHE_DIR`` or
``~/.cache/pocket-timelapse/``. The file name holds a hash of the source, the
compiler, its flags and the machine architecture, so an edited source or another machine never loads a
stale library. The library is written to a temporary file and renamed into place, so processes building
concurrently never load a half-written one.

It serves CPU float32 tensors only, and its backward is not itself differentiable; ``rasterize(...,
method="auto")`` uses it where it applies and falls back to ``rasterize_windows`` (PyTorch) elsewhere and
when it cannot be built (no compiler, compile error, unwritable cache): one warning names the reason,
``available()`` and ``unavailable_reason()`` report it.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch
from torch.autograd.function import once_differentiable

from ptl_core.splat._constants import CUTOFF_Q, WINDOW_HALF_WIDTHS

log = logging.getLogger(__name__)

SOURCE = Path(__file__).resolve().parent / "csrc" / "window_splat.cpp"
CXX = os.environ.get("PTL_CXX", "g++")
# No -march=native (the cache may be shared between machines) and no -ffast-math: q must be computed in
# the reference's order, without fused multiply-adds, so that both cut the same pixels at q <= 9.
# -fno-trapping-math lets the pixel loops (selects) vectorise; it changes no value.
CXXFLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
            "-pthread")
ABI_VERSION = 1
_BINS = torch.tensor(WINDOW_HALF_WIDTHS, dtype=torch.int32)

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_reason: str | None = None
_tried = False


class BuildError(RuntimeError):
    """The compiled rasteriser cannot be built or loaded here (the message says why)."""


def cache_dir() -> Path:
    """Where built libraries are kept: ``$PTL_CACHE_DIR`` or ``~/.cache/pocket-timelapse``."""
    return Path(os.environ.get("PTL_CACHE_DIR") or Path.home() / ".cache" / "pocket-timelapse")


def library_path() -> Path:
    """The cached library's path for the current source, compiler, flags and machine."""
    h = hashlib.sha256()
    for part in (SOURCE.read_bytes(), CXX.encode(), " ".join(CXXFLAGS).encode(), platform.machine().encode(),
                 sys.platform.encode()):
        h.update(part)
        h.update(b"\0")
    return cache_dir() / f"window_splat-{h.hexdigest()[:16]}.so"


def build(path: Path | None = None) -> Path:
    """Compile the library to ``path`` (default ``library_path()``) unless it is already there.

    Raises
    ------
    BuildError
        No compiler, a compile error (with the compiler's message), a missing source or an unwritable
        cache directory.
    """
    try:
        path = library_path() if path is None else Path(path)
    except OSError as exc:
        raise BuildError(f"cannot read the source {SOURCE} ({exc})") from exc
    if path.exists():
        return path
    compiler = shutil.which(CXX)
    if compiler is None:
        raise BuildError(f"C++ compiler {CXX!r} not found (install g++, or set PTL_CXX)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + ".", suffix=".tmp")
        os.close(fd)
    except OSError as exc:
        raise BuildError(f"cannot write the build cache {path.parent} ({exc}); set PTL_CACHE_DIR") from exc
    try:
        try:
            proc = subprocess.run([compiler, *CXXFLAGS, str(SOURCE), "-o", tmp], capture_output=True, text=True,
                                  timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise BuildError(f"running {compiler} failed: {exc}") from exc
        if proc.returncode != 0:
            tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-12:])
            raise BuildError(f"{compiler} failed to compile {SOURCE.name} (exit {proc.returncode}):\n{tail}")
        os.chmod(tmp, 0o755)  # mkstemp made it private; the cache may be shared
        os.replace(tmp, path)  # atomic: a concurrent loader sees no file or the whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
    common = [p, p, p, p, i64, i64, i64, i64, p, i64, f32, i64]
    lib.ptl_splat_forward.argtypes = [*common, p]
    lib.ptl_splat_backward.argtypes = [*common, p, p, p, p]
    lib.ptl_splat_forward.restype = lib.ptl_splat_backward.restype = ctypes.c_int
    lib.ptl_splat_abi_version.restype = ctypes.c_int


def load() -> ctypes.CDLL:
    """Build if needed and load the library (once per process). Raises ``BuildError`` if it cannot."""
    global _lib, _reason, _tried
    with _lock:
        if not _tried:
            _tried = True
            try:
                try:
                    lib = ctypes.CDLL(str(build()))
                except OSError as exc:
                    raise BuildError(f"cannot load the built library: {exc}") from exc
                _declare(lib)
                if lib.ptl_splat_abi_version() != ABI_VERSION:
                    raise BuildError(f"library ABI {lib.ptl_splat_abi_version()} != {ABI_VERSION}")
                _lib = lib
            except BuildError as exc:
                _reason = str(exc)
                log.warning("compiled rasteriser unavailable, method 'auto' renders with the PyTorch one "
                            "(slower): %s", _reason)
    if _lib is None:
        raise BuildError(_reason)
    return _lib


def available() -> bool:
    """Whether the compiled rasteriser can be used here (builds it on the first call)."""
    try:
        load()
    except BuildError:
        return False
    return True


def unavailable_reason() -> str | None:
    """Why ``available()`` is False (None when it is available or not tried yet)."""
    return _reason


def _reset() -> None:
    """Forget the loaded library and any failure, so the next call builds again (for tests)."""
    global _lib, _reason, _tried
    with _lock:
        _lib, _reason, _tried = None, None, False


def supports(*tensors: torch.Tensor) -> bool:
    """True if every tensor is a CPU float32 one (what the library computes with)."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _common(means, conic, amps, half_width, height, width):
    return (_ptr(means), _ptr(conic), _ptr(amps), _ptr(half_width), means.shape[0], amps.shape[1], height, width,
            _ptr(_BINS), len(WINDOW_HALF_WIDTHS), CUTOFF_Q, torch.get_num_threads())


class _CompiledWindowSplat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, conic, amps, half_width, height, width):
        lib = load()
        means, conic, amps, half_width = (t.detach().contiguous() for t in (means, conic, amps, half_width))
        out = torch.empty(amps.shape[1], height, width, dtype=torch.float32)
        rc = lib.ptl_splat_forward(*_common(means, conic, amps, half_width, height, width), _ptr(out))
        if rc != 0:
            raise RuntimeError(f"ptl_splat_forward failed (code {rc})")
        ctx.save_for_backward(means, conic, amps, half_width)
        ctx.size = (height, width)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        means, conic, amps, half_width = ctx.saved_tensors
        height, width = ctx.size
        grad_out = grad_out.to(torch.float32).contiguous()
        g_means, g_conic, g_amps = torch.empty_like(means), torch.empty_like(conic), torch.empty_like(amps)
        rc = load().ptl_splat_backward(*_common(means, conic, amps, half_width, height, width), _ptr(grad_out),
                                       _ptr(g_means), _ptr(g_conic), _ptr(g_amps))
        if rc != 0:
            raise RuntimeError(f"ptl_splat_backward failed (code {rc})")
        return g_means, g_conic, g_amps, None, None, None


def rasterize_compiled(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
                       height: int, width: int) -> torch.Tensor:
    """The binned-window image of ``rasterize_windows`` from the compiled library. Returns ``(C, H, W)``.

    Same arguments as ``ptl_core.splat.raster.rasterize_windows``; all four tensors must be CPU float32.
    Gradients flow to ``means``, ``conic`` and ``amps`` (once: the backward is not differentiable).

    Raises
    ------
    BuildError
        The library cannot be built or loaded here (``unavailable_reason()`` says why).
    TypeError
        A tensor is not on the CPU or not float32.
    """
    if not supports(means, conic, amps, half_width):
        raise TypeError("the compiled rasteriser takes CPU float32 tensors; use method='windows' (or 'auto') "
                        "for other devices and dtypes")
    n = means.shape[0]
    if (means.shape != (n, 2) or conic.shape != (n, 3) or amps.ndim != 2 or amps.shape[0] != n
            or half_width.shape != (n,)):  # the library reads raw memory: shapes must be right
        raise ValueError(f"shapes do not match: means {tuple(means.shape)}, conic {tuple(conic.shape)}, "
                         f"amps {tuple(amps.shape)}, half_width {tuple(half_width.shape)}")
    return _CompiledWindowSplat.apply(means, conic, amps, half_width, int(height), int(width))
