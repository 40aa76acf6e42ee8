"""The controller's native hot path: ``gimc_ros/ros/hotloop.c`` built, loaded and driven.

:func:`load` compiles the C file with gcc on first use (cached per source and interpreter in
``$GIMC_NATIVE_CACHE`` or ``~/.cache/gimc_ros``) against the rcl headers and libraries the ROS 2
wheels install into the venv, and loads it with ctypes, whose foreign calls release the GIL.
The two matrix products call numpy's own ``cblas_dgemv`` (from the OpenBLAS numpy bundles,
passed by address), so the C step is bit-identical to :class:`GimcStepper`; :func:`load` checks
that on a few hundred samples and refuses the library otherwise (:class:`NativeUnavailable`).

:class:`NativeStepper` is the C stepper alone (the check, the tests); :class:`NativeLoop` the
whole measurement -> command loop on rclpy's own endpoints (used by ``controller_node``).
"""
from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("hotloop.c")
#: ops and events, in the order of the C enums
OPS = ("stop", "commanding", "activate", "reset", "coil_off", "reference", "hold", "shift", "lockstep",
       "ref_begin", "ref_add", "ref_end", "threshold", "energy_threshold", "persistent_threshold",
       "step_threshold", "rule", "off_ratio", "dwell_s", "probe_s", "max_dwell_s", "hold_s", "quiet_s",
       "settle_s", "mode", "switch_init", "ramp_rate", "switch_reset")
OP = {n: i for i, n in enumerate(OPS)}
MAX_OPS = 256  #: hotloop.c's op queue (MAX_OPS there; tests/test_native.py checks)
#: a scenario's reference schedule goes to the loop in one group of ops (lockstep, ref_begin, the
#: events, ref_end, shift: 4 + n), while a configuration sync (16 ops) and the evidence holds of
#: a replayed events history (50: its depth) may be queued already; tests/test_native.py checks
MAX_REFERENCE_EVENTS = MAX_OPS - 4 - 16 - 50 - 10
EVENTS = ("stale", "lost", "back", "reset", "reference", "switch", "active")
ACTIVE = ("K0", "K", "K0->K", "K->K0", "SAFE")
_I64P = ctypes.POINTER(ctypes.c_int64)
_DP = ctypes.POINTER(ctypes.c_double)


class NativeUnavailable(RuntimeError):
    """The native hot path cannot be built or did not pass its check (the reason is the message)."""


def _dgemv_address() -> int:
    """numpy's cblas_dgemv (ILP64, as numpy.dot calls it): the address, or NativeUnavailable."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*.so*"))
    for path in libs:
        lib = ctypes.CDLL(path)
        for name in ("scipy_cblas_dgemv64_", "cblas_dgemv64_"):
            fn = getattr(lib, name, None)
            if fn is not None:
                return ctypes.cast(fn, ctypes.c_void_p).value
    raise NativeUnavailable(f"no 64-bit cblas_dgemv in numpy's bundled BLAS ({libs or 'none found'})")


def _prefixes() -> list[Path]:
    """Where rcl's headers and libraries are: the venv (the PyPI wheels), then $AMENT_PREFIX_PATH
    (a sourced ROS 2 install)."""
    out = [Path(sys.prefix)] + [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [p for p in dict.fromkeys(out) if (p / "include" / "rcl").is_dir()]


def _build(out: Path, source: Path) -> None:
    prefixes = _prefixes()
    if not prefixes:
        raise NativeUnavailable(f"no rcl headers under {sys.prefix}/include or $AMENT_PREFIX_PATH")
    incs = [f"-I{d}" for p in prefixes for d in sorted(glob.glob(str(p / "include" / "*"))) if os.path.isdir(d)]
    libs = [a for p in prefixes for a in (f"-L{p / 'lib'}", f"-Wl,-rpath,{p / 'lib'}")]
    cmd = ["gcc", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-o", str(out), str(source),
           *incs, *libs, "-lrcl", "-lrcutils", "-lrmw", "-lpthread", "-lm"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NativeUnavailable(f"gcc failed to run: {e}") from e
    if r.returncode != 0:
        raise NativeUnavailable(f"gcc exited {r.returncode}: {r.stderr.strip()[-1500:]}")


def _text_of(source: Path, seen: set | None = None) -> bytes:
    """The source and, recursively, the local headers it includes (``#include "name"``): what
    the build depends on, so a changed header rebuilds."""
    seen = set() if seen is None else seen
    seen.add(source)
    text = source.read_bytes()
    for m in re.finditer(rb'^#include "([^"]+)"', text, re.M):
        dep = source.with_name(m.group(1).decode())
        if dep not in seen:
            text += _text_of(dep, seen)
    return text


def library_path(source: Path = SOURCE) -> Path:
    """Where the built library of this source (and its local headers) and interpreter lives
    (built by :func:`load`)."""
    key = hashlib.sha1(_text_of(source) + sys.prefix.encode() + sys.version.encode()).hexdigest()[:16]
    cache = Path(os.environ.get("GIMC_NATIVE_CACHE") or Path.home() / ".cache" / "gimc_ros")
    return cache / f"{source.stem}-{key}.so"


def build_and_load(source: Path, loader=ctypes.CDLL) -> ctypes.CDLL:
    """The library of ``source`` (gcc on first use, then cached), loaded by ``loader``
    (``ctypes.CDLL``: calls release the GIL; ``ctypes.PyDLL``: they keep it, for calls of a
    microsecond); NativeUnavailable with the reason. Used for hotloop.c here, plantio.c
    (:mod:`gimc_ros.ros.plant_native`) and simstep.c (:mod:`gimc_ros.ros.sim_native`)."""
    path = library_path(source)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
        os.close(fd)
        try:
            _build(Path(tmp), source)
            os.replace(tmp, path)  # atomic: processes building at once each write their own
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    try:
        return loader(str(path))
    except OSError as e:
        raise NativeUnavailable(f"cannot load {path}: {e}") from e


_LIB = None


def load() -> ctypes.CDLL:
    """Build (once per source and interpreter) and load the library, then check it against
    :class:`GimcStepper`. Raises :class:`NativeUnavailable` with the reason."""
    global _LIB
    if _LIB is not None:
        return _LIB
    lib = build_and_load(SOURCE)
    _declare(lib)
    lib.gh_dgemv = _dgemv_address()
    _self_check(lib)
    _LIB = lib
    return lib


def _declare(lib) -> None:
    vp, i64, d, i = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    sig = {
        "gh_new": ([], vp), "gh_free": ([vp], None), "gh_set_dgemv": ([vp, vp], None),
        "gh_load": ([vp, i, _DP, _DP, _DP, _I64P, _DP], i), "gh_unload": ([vp], None),
        "gh_attach": ([vp, vp, vp, vp, vp, vp, vp, ctypes.c_char_p, i, i, ctypes.c_char_p, i, ctypes.c_char_p, i,
                       i64, i64, d], i),
        "gh_set_probes": ([vp, _DP, _DP, _DP, _DP, _DP, _DP, i64], None),
        "gh_set_trace": ([vp, _I64P, _I64P, _DP, i64], None),
        "gh_post": ([vp, i, ctypes.POINTER(i), _DP, _I64P], i),
        "gh_wait_event": ([vp, ctypes.POINTER(i), ctypes.POINTER(i), _I64P, _DP, i], i),
        "gh_wake_events": ([vp], None), "gh_stat_names": ([], ctypes.c_char_p), "gh_stats": ([vp, _DP], i),
        "gh_ring_since": ([vp, i, _I64P], i), "gh_step": ([vp, d, d, _DP], i),
        "gh_hold_evidence": ([vp, i64], None), "gh_apply_ops": ([vp], None), "gh_reset": ([vp], None),
        "gh_run": ([vp], i),
    }
    declare(lib, sig)


def declare(lib, sig: dict) -> None:
    """Set each function's ctypes signature: ``{name: ([argtypes], restype)}``."""
    for name, (args, res) in sig.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res


def _self_check(lib) -> None:
    """A few hundred samples of the C stepper against GimcStepper: identical or refused."""
    from ..control.design import GimcDesign, load_threshold
    from ..control.stepper import GimcStepper

    design = GimcDesign.build()
    py = GimcStepper(design, load_threshold(), arm_after_s=0.05)
    c = NativeStepper(py, lib)
    rng = np.random.default_rng(7)
    gaps = 5e-3 + 2e-6 * rng.standard_normal(400) + 3e-4 * (np.arange(400) > 200)
    for k, y in enumerate(gaps.tolist()):
        ref = 1e-3 if k >= 300 else 0.0
        a, b = py.step(y, ref), c.step(y, ref)
        if (a.current_A, a.residual_r, a.residual_f, a.switch_on) != (b[0], b[2], b[1], bool(b[7])):
            raise NativeUnavailable(f"the C step differs from GimcStepper at sample {k}: {a.current_A!r} vs {b[0]!r}")
    c.close()


def _ops(items) -> tuple:
    n = len(items)
    codes = (ctypes.c_int * n)(*[OP[c] for c, _, _ in items])
    vals = (ctypes.c_double * n)(*[float(v) for _, v, _ in items])
    ivals = (ctypes.c_int64 * n)(*[int(iv) for _, _, iv in items])
    return n, codes, vals, ivals


def config_ops(stepper) -> list:
    """The stepper's configuration as one group of ops (then the switch re-armed by the caller)."""
    from ..control.detector import SWITCH_RULES
    from ..control.stepper import MODES

    c = stepper.export()["config"]
    names = ("threshold", "energy_threshold", "persistent_threshold", "step_threshold", "off_ratio", "dwell_s",
             "probe_s", "max_dwell_s", "hold_s", "quiet_s", "settle_s", "ramp_rate")
    ops = [(n, c[n], 0) for n in names]
    ops += [("rule", SWITCH_RULES.index(c["rule"]), 0), ("mode", MODES.index(c["mode"]), 0),
            ("switch_init", c["switch_init"], 0)]
    return ops


class _Handle:
    def __init__(self, lib):
        self.lib = lib
        self.h = lib.gh_new()
        if not self.h:
            raise NativeUnavailable("gh_new: out of memory")
        lib.gh_set_dgemv(self.h, lib.gh_dgemv)

    def post(self, items) -> None:
        """Any thread: one group of ops (``(name, value, int value)``), applied together (none
        after :meth:`close`)."""
        if self.h is None:
            return
        if self.lib.gh_post(self.h, *_ops(items)) != 0:
            raise RuntimeError("native op queue full")

    def load_stepper(self, stepper, reset_switch: bool = True) -> None:
        """The stepper's matrices and configuration (only while not commanding)."""
        e = stepper.export()
        self._keep = [np.ascontiguousarray(e[k], dtype=float) for k in ("Cout", "Phi", "xo_seed")]
        ints = np.asarray(e["ints"], dtype=np.int64)
        dbl = np.asarray(e["doubles"], dtype=float)
        self._keep += [ints, dbl]
        p = [a.ctypes.data_as(_DP) for a in self._keep[:3]]
        if self.lib.gh_load(self.h, e["n"], *p, ints.ctypes.data_as(_I64P), dbl.ctypes.data_as(_DP)) != 0:
            raise NativeUnavailable(f"stepper of {e['n']} states: too large for the native path")
        self.sync(stepper, reset_switch)

    def sync(self, stepper, reset_switch: bool = False) -> None:
        """The stepper's configuration now; ``reset_switch``: re-armed (a new rule or detector)."""
        self.post(config_ops(stepper) + ([("switch_reset", 0, 0)] if reset_switch else []))

    def stats(self) -> dict:
        """The counters (gh_stat_names), {} after :meth:`close`."""
        if self.h is None:
            return {}
        names = self.lib.gh_stat_names().decode().split(",")
        out = (ctypes.c_double * len(names))()
        self.lib.gh_stats(self.h, out)
        return dict(zip(names, out))

    def close(self) -> None:
        if self.h:
            self.lib.gh_free(self.h)
            self.h = None


class NativeStepper(_Handle):
    """The C stepper of ``stepper``'s design and configuration, stepped from Python: ``step``
    returns (current_A, f, r, energy, slow, gated, held, switch_on, valid, q_gain, last_cause)."""

    def __init__(self, stepper, lib=None):
        super().__init__(lib or load())
        self.load_stepper(stepper)
        self.lib.gh_apply_ops(self.h)
        self.lib.gh_reset(self.h)
        self._res = (ctypes.c_double * 11)()

    def step(self, gap_m: float, reference_m: float = 0.0) -> tuple:
        self.lib.gh_step(self.h, gap_m, reference_m, self._res)
        return tuple(self._res)

    def hold_evidence(self, n: int) -> None:
        self.lib.gh_hold_evidence(self.h, n)

    def reset(self) -> None:
        self.lib.gh_reset(self.h)

    def apply(self, items) -> None:
        """Post ops and apply them now (what the loop does before a sample)."""
        self.post(items)
        self.lib.gh_apply_ops(self.h)


class NativeRing:
    """A statistics ring of the loop, read like :class:`gimc_ros.ros.diagnostics.Ring`."""

    def __init__(self, loop: NativeLoop, which: int):
        self._loop, self._which = loop, which
        self._buf = (ctypes.c_int64 * 4096)()

    def since_last(self) -> list:
        if self._loop.h is None:
            return []
        n = self._loop.lib.gh_ring_since(self._loop.h, self._which, self._buf)
        return list(self._buf[:n])


class NativeLoop(_Handle):
    """The measurement -> command loop in C on rclpy's own endpoints. ``run()`` blocks (GIL
    released) until :meth:`stop`; :meth:`next_event` hands transitions to a Python thread."""

    def __init__(self, ctx, sub, pub_cmd, pub_r, pub_f, pub_sw, cmd_packer, f64_packer, bool_packer,
                 stale_ns: int, lost_ns: int, lost_current_A: float, lib=None):
        super().__init__(lib or load())
        cmd, f64, b = bytes(cmd_packer.buf), bytes(f64_packer.buf), bytes(bool_packer.buf)
        r = self.lib.gh_attach(self.h, ctx.pointer, sub.pointer, pub_cmd.pointer, pub_r.pointer, pub_f.pointer,
                               pub_sw.pointer, cmd, len(cmd), cmd_packer.off_effort, f64, len(f64), b, len(b),
                               int(stale_ns), int(lost_ns), float(lost_current_A))
        if r != 0:
            raise NativeUnavailable(f"gh_attach failed ({r})")
        self._ev = (ctypes.c_int(), ctypes.c_int(), ctypes.c_int64(), (ctypes.c_double * 6)())

    def set_probes(self, probes: dict, capacity: int) -> None:
        arrs = [probes[n].a for n in ("stamp", "rx", "unpack", "step", "pub", "mon")]
        self.lib.gh_set_probes(self.h, *[a.ctypes.data_as(_DP) for a in arrs], int(capacity))

    def set_trace(self, trace) -> None:
        self.lib.gh_set_trace(self.h, trace.stamps.ctypes.data_as(_I64P), trace.keys.ctypes.data_as(_I64P),
                              trace.values.ctypes.data_as(_DP), len(trace.stamps))

    def run(self) -> int:
        return self.lib.gh_run(self.h)

    def stop(self) -> None:
        self.post([("stop", 0, 0)])
        self.lib.gh_wake_events(self.h)

    def next_event(self, timeout_ms: int = 200):
        """A Python thread: (name, code, stamp, values) of the next transition, or None."""
        k, c, s, d = self._ev
        if not self.lib.gh_wait_event(self.h, ctypes.byref(k), ctypes.byref(c), ctypes.byref(s), d, timeout_ms):
            return None
        return EVENTS[k.value], c.value, s.value, list(d)
