"""Shared helpers of the benchmarks: the grasp search they measure, result files, machine
description, timing, peak-memory sampling."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import re
import resource
import statistics
import sys
import threading
import time

RESULTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


# -- the grasp search --------------------------------------------------------------------------
def grasp_config(**flags):
    """The configuration of ``python -m jaxgrasp.run`` with ``flags`` (the CLI's flag names,
    e.g. ``objective=``, ``size=``, ``search=dict(population=...)``) applied."""
    from jaxgrasp import fitness
    from jaxgrasp.config import resolve

    return resolve(flags=flags or None, valid_weights=set(fitness.TERMS))


def grasp_setup(cfg=None, **build_kw):
    """``(cfg, problem, box, search)``: the grasp search of ``cfg`` (default: the CLI's default
    job, the paper's Example 1), built as the CLI builds it. Every benchmark builds its grasp
    search here."""
    from jaxgrasp.config import build, resolve

    cfg = resolve() if cfg is None else cfg
    problem, box, search = build(cfg, **build_kw)
    return cfg, problem, box, search


def search_evaluations(config, generations: int) -> int:
    """Fitness evaluations of a search (``config``: its ``GAConfig``) of ``generations``: the
    initial population's ``1 + init_rounds`` rounds, then two offspring sets of the non-elites
    each generation."""
    return (config.population_size * (1 + config.init_rounds)
            + generations * 2 * (config.population_size - config.num_elites))


# -- result files ------------------------------------------------------------------------------
_VENDOR_WORDS = {"nvidia", "tesla", "geforce", "quadro", "amd", "radeon", "instinct"}


def short_device_name(kind: str) -> str:
    """A device kind's short model name in lower case: ``"NVIDIA H100 80GB HBM3"`` -> ``"h100"``,
    ``"NVIDIA A100-SXM4-40GB"`` -> ``"a100"``, ``"NVIDIA GeForce RTX 4090"`` -> ``"rtx4090"``."""
    words = [w for w in re.split(r"[\s_]+", kind.strip()) if w and w.lower() not in _VENDOR_WORDS]
    if not words:
        return ""
    name = words[0].split("-")[0]
    if not any(ch.isdigit() for ch in name) and len(words) > 1:  # "RTX 4090", "TPU v4"
        name += words[1].split("-")[0]
    return re.sub(r"[^a-z0-9]", "", name.lower())


def device_name() -> str:
    """``"cpu"`` or the short name of JAX's default device (:func:`short_device_name`)."""
    import jax

    device = jax.devices()[0]
    if device.platform == "cpu":
        return "cpu"
    return short_device_name(str(device.device_kind)) or device.platform


def result_path(benchmark: str, *settings: str, device: str | None = None) -> str:
    """``benchmarks/results/<benchmark>[-<setting>...]_<device>.json``: a benchmark's result
    file, overwritten by its next run in the same setting on the same kind of device
    (``device`` default :func:`device_name`). Empty settings are left out."""
    name = "-".join([benchmark, *(s for s in settings if s)])
    return os.path.join(RESULTS_DIR, f"{name}_{device or device_name()}.json")


def jsonable(x):
    """A JSON-safe copy of ``x``: NaN and infinities -> None, tuples -> lists, NumPy scalars and
    arrays -> Python numbers and lists."""
    import numpy as np

    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def write_json(path: str, doc) -> str:
    """Write ``doc`` (:func:`jsonable`) as JSON to ``path`` atomically, its folder made if
    needed; returns ``path``."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(jsonable(doc), f, indent=1, allow_nan=False)
    os.replace(tmp, path)
    return path


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """The machine a result was measured on: CPU, platform, Python, JAX devices, load."""
    import jax

    devices = jax.devices()
    info = {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax_backend": jax.default_backend(),
        "devices": [f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in devices],
        "device_count": len(devices),
    }
    if jax.default_backend() == "gpu":
        info["gpu_name"] = devices[0].device_kind
    try:
        info["load_average_at_start"] = os.getloadavg()
    except OSError:
        pass
    return info


def package_versions() -> dict:
    """Versions of jaxgrasp and of the packages the benchmarks use (those installed)."""
    import jaxgrasp

    out = {"jaxgrasp": jaxgrasp.__version__}
    for name in ("jax", "jaxlib", "numpy", "optax", "mujoco", "mujoco-mjx", "deap", "evosax",
                 "flax", "jax-cuda12-plugin"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def finish(result: dict, path: str | None, quiet: bool = False) -> dict:
    """``result`` with the machine and package versions added, written as JSON to ``path``
    (when given; ``quiet``: without saying so)."""
    result.update(machine=machine_info(), versions=package_versions())
    if path:
        write_json(path, result)
        if not quiet:
            print(f"wrote {path}")
    return result


def ru_maxrss_bytes() -> int:
    """The process's high-water resident set size (Linux reports KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) * (1 if sys.platform == "darwin" else 1024)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class PeakRSS:
    """Samples the resident set size every ``interval`` s in a thread while in the block.

    ``peak`` is the largest RSS seen, ``start`` the RSS at entry; RSS is process-wide, so it
    includes everything already allocated (JAX runtime, earlier arrays).
    """

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.start = self.peak = 0
        self._stop = threading.Event()

    def _loop(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            self._stop.wait(self.interval)

    def __enter__(self):
        self.start = self.peak = _rss_bytes()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())
        return False


def device_peak_bytes():
    """``memory_stats()['peak_bytes_in_use']`` of the default device, if it reports one."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # CPU devices may not implement it
        return None
    if not stats:
        return None
    return stats.get("peak_bytes_in_use")


def time_repeats(fn, repeats: int, budget_s: float, warmup: bool = True):
    """Call ``fn()`` (which must block until done) ``repeats`` times after one warm-up call.

    Stops early (after at least one timed call) once ``budget_s`` seconds of timed calls are
    spent. Returns ``dict(first_s, times, median_s, result)`` -- ``first_s`` is the warm-up.
    """
    first = None
    result = None
    if warmup:
        t = time.perf_counter()
        result = fn()
        first = time.perf_counter() - t
    times = []
    spent = 0.0
    while len(times) < max(repeats, 1):
        t = time.perf_counter()
        result = fn()
        dt = time.perf_counter() - t
        times.append(dt)
        spent += dt
        if spent > budget_s:
            break
    return {"first_s": first, "times": times, "median_s": statistics.median(times),
            "result": result}
