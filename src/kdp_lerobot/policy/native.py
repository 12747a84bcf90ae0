"""The CPU fast path's C kernel (``kernels/kdp_step.c``): build, safe cache, weight layout, checked calls.

A denoising loop calls the denoiser ~100 times per decision on 8 action tokens; in eager PyTorch
each of its ~90 tiny ops per call costs its dispatch overhead, not its arithmetic. ``kdp_sample``
runs a whole decision (every denoiser call and scheduler update) in one C call, and runs only the
experts each token chose. It computes :meth:`KDPDenoiser.denoise
<kdp_lerobot.policy.denoiser.KDPDenoiser.denoise>` from the module's own parameters (tests compare
the two); :class:`~kdp_lerobot.policy.backends.NativeBackend` is its only user.

**The weight layout is defined once**, by :data:`GLOBAL_WEIGHTS` and :data:`LAYER_WEIGHTS` below:
each entry names a tensor, the module parameter it is read from, and its shape in config symbols.
At build time :func:`layout_header` turns these tables (and :data:`DIMS`, :data:`COEFFICIENTS`,
:data:`ACTIVATIONS`) into the C enums the kernel indexes by name (``L_QKV_T``) and a layout string
the library reports (``kdp_layout()``); the header is part of the cache key. Before use the loaded
library's layout string must equal the table's (:class:`LayoutError` otherwise), and every packed
tensor is checked against its entry's shape, dtype and contiguity; every call checks its arguments'
shapes, dtype, device and contiguity before C sees a pointer (the C code trusts the dims).

Building: ``cc -O3 -march=native`` (about a second), source piped in after the generated header,
cached under ``$KDP_LEROBOT_CACHE`` or ``~/.cache/kdp_lerobot`` (else a per-user folder in the temp
dir), keyed by the source, the layout, the compiler and the CPU's feature flags; builds of one
folder are serialized by a file lock; a damaged cached file is rebuilt. Where no compiler works, or
with ``KDP_NATIVE=0``, the module path runs instead (one warning says why).

Loading a library runs its code in this process, so a cache folder is used only if nobody else can
put a file in it: the folder must be owned by this user and not writable by its group or others
(new folders are made 0o700), and every folder above it (symlinks resolved) owned by this user or
root and not writable by others unless sticky (like ``/tmp``). A cached file must be a regular file
(not a symlink) owned by this user and not group/other-writable, else it is built again. When no
folder passes, the module path runs (one warning names the folder and the problem). Where the OS
has no user ids (Windows) none of this is checked.

Top-k ties (exactly equal router logits) go to the lower expert index here; ``torch.topk`` does not
promise an order, so on exact ties the two paths may choose different experts.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import re
import shlex
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .sampling import StepCoefficients

try:
    import fcntl
except ImportError:  # Windows: builds are not serialized (a temporary name + rename keeps them safe)
    fcntl = None

logger = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("kernels") / "kdp_step.c"
FLAGS = ("-O3", "-ffp-contract=fast", "-std=c11", "-shared", "-fPIC")
#: Tuning for the build machine, tried in this order.
ARCH_FLAGS = (("-march=native",), ("-mcpu=native",), ())
COMPILE_TIMEOUT_S = 120
#: Up to this many action tokens per call (batch x horizon) a decision runs in the C kernel; above,
#: the module's batched matmuls (MKL) are faster.
MAX_TOKENS = 128


# -------------------------------------------------------------------------------------------------
# The layout: the one definition both the packing code and the C enums come from.
# -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Weight:
    """One tensor the kernel reads: ``name`` (the C enum is ``G_``/``L_`` + NAME), the parameter it
    comes from (attribute path on the denoiser, or on a decoder layer), its shape in the symbols of
    :data:`DIMS` (``"3d"`` = 3 * d, ``"d+A"`` = d + A), whether it is the transpose of that
    parameter ([out, in] -> [in, out]), and for which feed-forward kind it exists (``"moe"`` /
    ``"dense"``; ``"shared"``: a MoE with a shared expert; else always). Absent: NULL."""

    name: str
    source: str
    shape: tuple[str, ...]
    transpose: bool = False
    only: str | None = None


#: The kernel's dims vector (enum D_*): each value from (config, action dim, batch size); see :func:`dims_of`.
DIMS: dict[str, Callable[[Any, int, int], int]] = {
    "B": lambda c, a, b: b,
    "H": lambda c, a, b: c.horizon,
    "A": lambda c, a, b: a,
    "d": lambda c, a, b: c.n_emb,
    "nh": lambda c, a, b: c.n_head,
    "M": lambda c, a, b: 1 + c.n_obs_steps,  # memory tokens: time + observation steps
    "L": lambda c, a, b: c.n_layer,
    "N": lambda c, a, b: c.n_experts if c.use_moe else 1,
    "k": lambda c, a, b: c.top_k if c.use_moe else 1,
    "hid": lambda c, a, b: c.expert_hidden_dim if c.use_moe else c.top_k * c.expert_hidden_dim,
    "causal": lambda c, a, b: int(c.causal_attn),
    "act": lambda c, a, b: ACTIVATIONS.index(c.ffn_activation),
    "moe": lambda c, a, b: int(c.use_moe),
    "route": lambda c, a, b: list(ROUTES).index(c.router_input) if c.use_moe else 0,
    "shid": lambda c, a, b: c.shared_expert_hidden_dim if c.use_moe else 0,  # 0: no shared expert
}
GLOBAL_WEIGHTS = (
    Weight("in_t", "input_emb.weight", ("A", "d"), transpose=True),
    Weight("in_b", "input_emb.bias", ("d",)),
    Weight("pos", "pos_emb", ("H", "d")),
    Weight("lnf_w", "ln_f.weight", ("d",)),
    Weight("lnf_b", "ln_f.bias", ("d",)),
    Weight("head_t", "head.weight", ("d", "A"), transpose=True),
    Weight("head_b", "head.bias", ("A",)),
)
LAYER_WEIGHTS = (
    Weight("ln1_w", "ln1.weight", ("d",)),
    Weight("ln1_b", "ln1.bias", ("d",)),
    Weight("qkv_t", "self_attn.qkv.weight", ("d", "3d"), transpose=True),
    Weight("qkv_b", "self_attn.qkv.bias", ("3d",)),
    Weight("so_t", "self_attn.out.weight", ("d", "d"), transpose=True),
    Weight("so_b", "self_attn.out.bias", ("d",)),
    Weight("ln2_w", "ln2.weight", ("d",)),
    Weight("ln2_b", "ln2.bias", ("d",)),
    Weight("cq_t", "cross_attn.q.weight", ("d", "d"), transpose=True),
    Weight("cq_b", "cross_attn.q.bias", ("d",)),
    Weight("kv_t", "cross_attn.kv.weight", ("d", "2d"), transpose=True),
    Weight("kv_b", "cross_attn.kv.bias", ("2d",)),
    Weight("co_t", "cross_attn.out.weight", ("d", "d"), transpose=True),
    Weight("co_b", "cross_attn.out.bias", ("d",)),
    Weight("ln3_w", "ln3.weight", ("d",)),
    Weight("ln3_b", "ln3.bias", ("d",)),
    Weight("router_t", "ffn.router.weight", ("d", "N"), transpose=True, only="moe"),
    Weight("w1", "ffn.w1", ("N", "d", "hid"), only="moe"),
    Weight("b1", "ffn.b1", ("N", "hid"), only="moe"),
    Weight("w2", "ffn.w2", ("N", "hid", "d"), only="moe"),
    Weight("b2", "ffn.b2", ("N", "d"), only="moe"),
    Weight("fc1_t", "ffn.fc1.weight", ("d", "hid"), transpose=True, only="dense"),
    Weight("fc1_b", "ffn.fc1.bias", ("hid",), only="dense"),
    Weight("fc2_t", "ffn.fc2.weight", ("hid", "d"), transpose=True, only="dense"),
    Weight("fc2_b", "ffn.fc2.bias", ("d",), only="dense"),
    Weight("sh1_t", "ffn.shared.fc1.weight", ("d", "shid"), transpose=True, only="shared"),
    Weight("sh1_b", "ffn.shared.fc1.bias", ("shid",), only="shared"),
    Weight("sh2_t", "ffn.shared.fc2.weight", ("shid", "d"), transpose=True, only="shared"),
    Weight("sh2_b", "ffn.shared.fc2.bias", ("d",), only="shared"),
)
#: Per-step scheduler coefficients (enum C_*), from :class:`StepCoefficients` (see :func:`coefficient_table`).
COEFFICIENTS = ("sqrt_one_minus_abar", "sqrt_abar", "c_x0", "c_x", "c_eps", "sigma", "draw", "clip", "pred_sample")
ACTIVATIONS = ("silu", "gelu", "relu")
#: The routing designs the kernel runs (``config.router_input`` -> the C enum ROUTE_<name>). "scene"
#: and "token+scene" read per-decision scene logits [L, B, N] computed by the caller
#: (:class:`~kdp_lerobot.policy.backends.NativeBackend`: each layer's scene router on the scene
#: encoding, once per decision); "task" is not here: the module path runs it.
ROUTES = {"token": "token", "scene": "scene", "token+scene": "token_scene"}


class LayoutError(RuntimeError):
    """The kernel's layout and the Python table disagree, or a tensor does not fit its entry."""


def layout_string(global_weights=None, layer_weights=None) -> str:
    g = GLOBAL_WEIGHTS if global_weights is None else global_weights
    lw = LAYER_WEIGHTS if layer_weights is None else layer_weights
    return ";".join([
        "dims:" + ",".join(DIMS), "global:" + ",".join(w.name for w in g), "layer:" + ",".join(w.name for w in lw),
        "coef:" + ",".join(COEFFICIENTS), "act:" + ",".join(ACTIVATIONS), "route:" + ",".join(ROUTES.values()),
    ])


def layout_header() -> str:
    """The C declarations generated from the tables (prepended to kdp_step.c at build time)."""
    def enum(prefix: str, names) -> str:
        return "enum { " + ", ".join(f"{prefix}{n.upper()}" for n in names) + f", {prefix}COUNT }};\n"

    return ("/* generated by kdp_lerobot.policy.native.layout_header from its Python tables: do not edit */\n"
            + enum("D_", DIMS) + enum("G_", [w.name for w in GLOBAL_WEIGHTS])
            + enum("L_", [w.name for w in LAYER_WEIGHTS]) + enum("C_", COEFFICIENTS) + enum("ACT_", ACTIVATIONS)
            + enum("ROUTE_", ROUTES.values())
            + f'#define KDP_LAYOUT "{layout_string()}"\n#line 1 "{SOURCE.name}"\n')


def dims_of(config, action_dim: int, batch_size: int) -> dict[str, int]:
    """The kernel's dims for a KDPConfig (also the symbols the layout's shapes use)."""
    return {name: int(value(config, action_dim, batch_size)) for name, value in DIMS.items()}


def supports_config(config) -> bool:
    """Whether the kernel implements this config's layer options (else the module path runs): its
    activation, and its routing design (all but ``router_input="task"``)."""
    return config.ffn_activation in ACTIVATIONS and (not config.use_moe or config.router_input in ROUTES)


def routes_by_scene(config) -> bool:
    """Whether the kernel needs the decision's scene logits (``"scene"``, ``"token+scene"``)."""
    return bool(config.use_moe) and config.router_input in ("scene", "token+scene")


def _size(symbol: str, dims: dict[str, int]) -> int:
    """A shape symbol's size: a sum of terms ``[int]name`` ("3d", "d+2A")."""
    total = 0
    for term in symbol.split("+"):
        m = re.fullmatch(r"(\d*)([A-Za-z_]\w*)", term.strip())
        if m is None or m.group(2) not in dims:
            raise LayoutError(f"shape symbol {symbol!r}: {term!r} is not [int]name with a name from DIMS {tuple(DIMS)}")
        total += int(m.group(1) or 1) * dims[m.group(2)]
    return total


def _tensor(entry: Weight, owner: nn.Module, dims: dict[str, int]) -> Tensor:
    obj = owner
    try:
        for part in entry.source.split("."):
            obj = getattr(obj, part)
    except AttributeError as exc:
        raise LayoutError(f"kernel weight {entry.name!r}: the module has no {entry.source!r} ({exc})") from None
    t = obj.detach()
    t = t.t() if entry.transpose else t
    expected = tuple(_size(s, dims) for s in entry.shape)
    if t.dim() == len(expected) + 1 and t.shape[0] == 1:  # pos_emb [1, H, d]
        t = t[0]
    if tuple(t.shape) != expected:
        raise LayoutError(f"kernel weight {entry.name!r} ({entry.source}{'^T' if entry.transpose else ''}) has shape "
                          f"{tuple(t.shape)}, the layout says {entry.shape} = {expected}")
    if t.dtype != torch.float32 or t.device.type != "cpu":
        raise LayoutError(f"kernel weight {entry.name!r} must be CPU float32, got {t.dtype} on {t.device}")
    return t.contiguous()


def pack(net: nn.Module, dims: dict[str, int]) -> list[Tensor | None]:
    """The denoiser's weights in the table's order: globals, then each layer's (None where absent)."""
    kinds = {None, "moe" if dims["moe"] else "dense"} | ({"shared"} if dims["shid"] else set())
    out: list[Tensor | None] = [_tensor(w, net, dims) for w in GLOBAL_WEIGHTS]
    for layer in net.layers:
        out += [_tensor(w, layer, dims) if w.only in kinds else None for w in LAYER_WEIGHTS]
    return out


def coefficient_table(coef: StepCoefficients) -> Tensor:
    """coef as the kernel's [n_steps, C_COUNT] float table, columns in :data:`COEFFICIENTS` order."""
    clip = -1.0 if coef.clip_range is None else coef.clip_range
    per_step = {"draw": [float(d) for d in coef.draws_noise], "clip": [clip] * coef.num_steps,
                "pred_sample": [float(coef.prediction_type != "epsilon")] * coef.num_steps}
    columns = [per_step[n] if n in per_step else list(getattr(coef, n)) for n in COEFFICIENTS]
    return torch.tensor(columns, dtype=torch.float32).t().contiguous()


# -------------------------------------------------------------------------------------------------
# Build and cache.
# -------------------------------------------------------------------------------------------------
def _uid() -> int | None:
    """This process's user id; None where the OS has none (Windows: cache folders are not checked)."""
    return os.getuid() if hasattr(os, "getuid") else None


def _cache_dirs() -> list[Path]:
    """Where to keep built kernels: the user's cache, else a per-user folder in the temp dir."""
    root = os.environ.get("KDP_LEROBOT_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "kdp_lerobot"
    )
    uid = _uid()
    return [Path(root), Path(tempfile.gettempdir()) / f"kdp_lerobot-{'user' if uid is None else uid}"]


class UnsafeCacheError(RuntimeError):
    """A cache folder that someone other than this user could put a library into."""


_OTHERS_WRITE = stat.S_IWGRP | stat.S_IWOTH
_REFUSE = "refusing to load compiled code from it"


def _private_folder(folder: Path, uid: int) -> Path:
    """``folder`` (made 0o700 if missing) with symlinks resolved, once it is checked to be safe to load
    code from: raises UnsafeCacheError (why not) or OSError (cannot be made)."""
    missing = [p for p in (folder, *folder.parents) if not os.path.lexists(p)]
    for path in reversed(missing):  # every level we make is private (as XDG asks), not per the umask
        try:
            os.mkdir(path, 0o700)
        except FileExistsError:
            continue  # made meanwhile, by another process or user: checked below like any existing folder
        os.chmod(path, 0o700)  # mkdir's mode is masked by the umask
    # Check and use the resolved path: a symlink swapped after the check then changes nothing.
    real = Path(os.path.realpath(folder))
    shown = str(folder) if real == folder else f"{folder} (-> {real})"
    st = os.lstat(real)
    if not stat.S_ISDIR(st.st_mode):
        raise UnsafeCacheError(f"kernel cache folder {shown} is not a directory")
    if st.st_uid != uid:
        raise UnsafeCacheError(f"kernel cache folder {shown} is owned by uid {st.st_uid}, not by this user "
                               f"(uid {uid}); {_REFUSE}")
    if st.st_mode & _OTHERS_WRITE:
        raise UnsafeCacheError(f"kernel cache folder {shown} is writable by other users (mode "
                               f"{stat.S_IMODE(st.st_mode):#o}); {_REFUSE} (chmod go-w it, or set KDP_LEROBOT_CACHE)")
    # Whoever can rename entries of a folder above could swap ours for theirs: each must be ours or
    # root's, and not writable by others unless sticky (entries then can be renamed only by their owner).
    for parent in real.parents:
        pst = os.stat(parent)
        if pst.st_uid not in (uid, 0):
            raise UnsafeCacheError(f"kernel cache folder {shown} is inside {parent}, owned by uid {pst.st_uid} "
                                   f"(neither this user nor root); {_REFUSE}")
        if pst.st_mode & _OTHERS_WRITE and not pst.st_mode & stat.S_ISVTX:
            raise UnsafeCacheError(f"kernel cache folder {shown} is inside {parent}, which is writable by other "
                                   f"users and not sticky (mode {stat.S_IMODE(pst.st_mode):#o}); {_REFUSE}")
    return real


def _trusted_file(lib: Path, uid: int | None) -> bool:
    """Whether ``lib`` exists and may be loaded; an existing file that may not is reported (then rebuilt)."""
    try:
        st = os.lstat(lib)
    except FileNotFoundError:
        return False
    if uid is None:
        return True
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        problem = "is a symlink" if stat.S_ISLNK(st.st_mode) else "is not a regular file"
    elif st.st_uid != uid:
        problem = f"is owned by uid {st.st_uid}, not by this user (uid {uid})"
    elif st.st_mode & _OTHERS_WRITE:
        problem = f"is writable by other users (mode {stat.S_IMODE(st.st_mode):#o})"
    else:
        return True
    logger.warning("cached KDP kernel %s %s; not loading it, building it again", lib, problem)
    return False


def _cpu_flags() -> str:
    """The CPU's feature flags (part of the cache key: the library is built with -march=native)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    try:  # macOS
        return subprocess.run(["sysctl", "-n", "machdep.cpu.brand_string", "machdep.cpu.features"],
                              capture_output=True, text=True, errors="replace", timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return platform.processor()


def _compiler() -> list[str] | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    return shlex.split(cc) if cc else None  # CC may carry arguments ("ccache gcc")


def _run(cmd: list[str], stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, input=stdin, capture_output=True, text=True, errors="replace",
                          timeout=COMPILE_TIMEOUT_S, check=False)


def _skipped_note(unsafe: list[str], lib: Path) -> Path:
    """``lib``, after warning about the unsafe folders passed over for it (the user should fix them)."""
    if unsafe:
        logger.warning("%s; using %s instead", "; ".join(unsafe), lib.parent)
    return lib



@contextmanager
def _build_lock(folder: Path):
    """Serialize builds into ``folder`` between processes (POSIX ``flock``; a no-op elsewhere)."""
    if fcntl is None:
        yield
        return
    fd = os.open(folder / ".build.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def build(force: bool = False) -> Path:
    """Compile the kernel (or find it in the cache) and return the shared library's path.

    Tries ``-march=native``, then ``-mcpu=native`` (compilers for ARM/POWER), then neither.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc/clang)")
    version = _run([*cc, "--version"]).stdout
    source = layout_header() + SOURCE.read_text()
    key = hashlib.sha256(b"\0".join([source.encode(), version.encode(), " ".join(FLAGS).encode(),
                                     _cpu_flags().encode(), platform.machine().encode()])).hexdigest()[:16]
    uid = _uid()
    errors, unsafe = [], []
    for folder in _cache_dirs():
        try:
            if uid is None:
                folder.mkdir(parents=True, exist_ok=True)
            else:
                folder = _private_folder(folder, uid)
        except UnsafeCacheError as exc:
            unsafe.append(str(exc))
            continue
        except OSError as exc:  # e.g. a read-only home: try the next folder
            errors.append(f"{folder}: {exc}")
            continue
        lib = folder / f"kdp_step-{key}.so"
        try:
            with _build_lock(folder):
                if not force and _trusted_file(lib, uid):
                    return _skipped_note(unsafe, lib)
                # Build to a temporary name and rename: a process never loads a half-written file.
                fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
                os.close(fd)
                try:
                    for arch in ARCH_FLAGS:
                        res = _run([*cc, *FLAGS, *arch, "-o", tmp, "-x", "c", "-", "-x", "none", "-lm"], source)
                        if res.returncode == 0:
                            if uid is not None:  # the linker makes its file per the umask; g+w would be refused
                                os.chmod(tmp, stat.S_IMODE(os.stat(tmp).st_mode) & ~_OTHERS_WRITE)
                            os.replace(tmp, lib)  # replaces a symlink itself, never its target
                            return _skipped_note(unsafe, lib)
                    raise RuntimeError(f"{' '.join(cc)} failed to build {SOURCE.name}:\n{res.stderr.strip()}")
                finally:
                    if os.path.exists(tmp):
                        os.unlink(tmp)
        except OSError as exc:
            errors.append(f"{folder}: {exc}")
            continue
    if unsafe and not errors:
        raise UnsafeCacheError("no safe cache folder for the kernel: " + "; ".join(unsafe))
    raise RuntimeError("no usable cache folder for the kernel: " + "; ".join(unsafe + errors))


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.kdp_layout.argtypes = []
    lib.kdp_layout.restype = ctypes.c_char_p
    lib.kdp_workspace_floats.argtypes = [ptr]
    lib.kdp_workspace_floats.restype = i64
    lib.kdp_denoise.argtypes = [ptr] * 9
    lib.kdp_denoise.restype = ctypes.c_int
    lib.kdp_time_memory.argtypes = [ptr, ptr, ptr, i64, ptr]
    lib.kdp_time_memory.restype = ctypes.c_int
    lib.kdp_sample.argtypes = [ptr, ptr, ptr, ptr, i64, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.kdp_sample.restype = ctypes.c_int
    return lib


def check_layout(lib: ctypes.CDLL) -> None:
    """Raise :class:`LayoutError` unless the library was built from this module's tables."""
    theirs, ours = lib.kdp_layout().decode(), layout_string()
    if theirs != ours:
        a, b = theirs.split(";"), ours.split(";")
        diff = next((f"{x!r} (kernel) vs {y!r} (table)" for x, y in zip(a, b, strict=False) if x != y), "")
        raise LayoutError(f"the loaded KDP kernel was built for another weight layout: {diff}")


@cache
def library() -> ctypes.CDLL | None:
    """The loaded kernel, or None (the module path runs) when disabled or unavailable; one warning says why."""
    if os.environ.get("KDP_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        logger.warning("KDP native kernel disabled (KDP_NATIVE=0): using the nn.Module path (slower)")
        return None
    try:
        try:
            lib = _load(build())
        except (OSError, AttributeError):  # a damaged cached file: build it again once
            lib = _load(build(force=True))
    except (OSError, AttributeError, RuntimeError, subprocess.SubprocessError) as exc:
        logger.warning("KDP native denoiser kernel unavailable, using the nn.Module path (slower): %s", exc)
        return None
    check_layout(lib)  # built from the header of these tables: a mismatch is a bug, not a fallback
    return lib


def available() -> bool:
    return library() is not None


# -------------------------------------------------------------------------------------------------
# Checked calls.
# -------------------------------------------------------------------------------------------------
def _check(t: Tensor, name: str, shape: tuple[int, ...]) -> int:
    """The data pointer of ``t`` after checking what the C code trusts: shape, float32, CPU, contiguous."""
    if tuple(t.shape) != shape or t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous():
        raise ValueError(f"KDP kernel: {name} must be a contiguous CPU float32 tensor of shape {shape}, got "
                         f"{t.dtype} {tuple(t.shape)} on {t.device}{'' if t.is_contiguous() else ' (not contiguous)'}")
    return t.data_ptr()


class Kernel:
    """The kernel bound to one denoiser's packed weights and one batch size (rebuild on parameter change).

    ``tensors`` keeps every tensor whose address is in the pointer table alive as long as this object.
    The workspace is shared by its calls: do not call one object from two threads at once.
    """

    def __init__(self, net: nn.Module, batch_size: int):
        lib = library()
        if lib is None:
            raise RuntimeError("KDP native kernel unavailable")
        check_layout(lib)  # the tables may have changed since the library was loaded
        self.lib = lib
        self.d = dims_of(net.config, net.head.out_features, batch_size)
        self.tensors = pack(net, self.d)
        if len(self.tensors) != len(GLOBAL_WEIGHTS) + self.d["L"] * len(LAYER_WEIGHTS):
            raise LayoutError(f"{len(self.tensors)} packed tensors for {self.d['L']} layers")
        self.dims = (ctypes.c_int64 * len(DIMS))(*[self.d[n] for n in DIMS])
        self.ptrs = (ctypes.c_void_p * len(self.tensors))(*[None if t is None else t.data_ptr() for t in self.tensors])
        self.work = torch.empty(int(lib.kdp_workspace_floats(self.dims)), dtype=torch.float32)
        d = self.d
        self.sample_shape = (d["B"], d["H"], d["A"])
        self.obs_shape = (d["B"], d["M"] - 1, d["d"])
        self.capture_shape = (2, d["L"], d["B"] * d["H"], d["N"])
        self.scene, self.router_input = routes_by_scene(net.config), net.config.router_input
        self.scene_shape = (d["L"], d["B"], d["N"])

    def _capture(self, capture: Tensor | None) -> int | None:
        if capture is None or not self.d["moe"]:  # a dense denoiser routes nothing
            return None
        return _check(capture, "capture", self.capture_shape)

    def _scene(self, scene_logits: Tensor | None) -> int | None:
        """The decision's scene logits [L, B, N]: required by the scene designs, refused by the others."""
        if not self.scene:
            if scene_logits is not None:
                raise ValueError("KDP kernel: scene_logits given to a kernel whose routers read no scene "
                                 f"(router_input={self.router_input!r})")
            return None
        if scene_logits is None:
            raise ValueError(f"KDP kernel: this routing design needs scene_logits of shape {self.scene_shape}")
        return _check(scene_logits, "scene_logits", self.scene_shape)

    def denoise(self, obs_tok: Tensor, time_tok: Tensor, sample: Tensor, capture: Tensor | None = None,
                scene_logits: Tensor | None = None) -> Tensor:
        """One denoiser call: obs tokens [B, n_obs, d], time token [d], sample [B, H, A] -> prediction;
        ``scene_logits`` [L, B, N] for the scene designs."""
        pred = torch.empty(self.sample_shape, dtype=torch.float32)
        self.lib.kdp_denoise(self.dims, self.ptrs, _check(obs_tok, "obs_tok", self.obs_shape),
                             _check(time_tok, "time_tok", (self.d["d"],)), _check(sample, "sample", self.sample_shape),
                             pred.data_ptr(), self.work.data_ptr(), self._capture(capture), self._scene(scene_logits))
        return pred

    def time_memory(self, time_tok: Tensor) -> Tensor:
        """The cross-attention keys/values of a schedule's time tokens [S, d] -> [L, S, 2d]: they depend
        on the step only, so a backend computes them once per schedule and every decision reuses them."""
        if time_tok.dim() != 2:
            raise ValueError(f"KDP kernel: time_tok must be [steps, {self.d['d']}], got shape {tuple(time_tok.shape)}")
        s = time_tok.shape[0]
        out = torch.empty(self.d["L"], s, 2 * self.d["d"], dtype=torch.float32)
        self.lib.kdp_time_memory(self.dims, self.ptrs, _check(time_tok, "time_tok", (s, self.d["d"])), s,
                                 out.data_ptr())
        return out

    def sample(self, obs_tok: Tensor, time_memory: Tensor, coef: Tensor, noise: Tensor, draws: Tensor,
               capture: Tensor | None = None, scene_logits: Tensor | None = None) -> Tensor:
        """The reverse process from ``noise`` [B, H, A] (returns a new tensor): the steps' time memory
        [L, S, 2d] (:meth:`time_memory`), the :func:`coefficient_table` [S, C_COUNT], the scheduler's
        draws [S, B, H, A]."""
        s = coef.shape[0]
        sample = noise.to(torch.float32, copy=True).contiguous()
        self.lib.kdp_sample(self.dims, self.ptrs, _check(obs_tok, "obs_tok", self.obs_shape),
                            _check(time_memory, "time_memory", (self.d["L"], s, 2 * self.d["d"])), s,
                            _check(coef, "coef", (s, len(COEFFICIENTS))), _check(draws, "draws", (s, *self.sample_shape)),
                            _check(sample, "noise", self.sample_shape), self.work.data_ptr(), self._capture(capture),
                            self._scene(scene_logits))
        return sample
