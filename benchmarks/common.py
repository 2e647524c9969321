"""Shared helpers of the benchmarks: machine description, timing, peak-memory sampling."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import resource
import statistics
import sys
import threading
import time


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
    out = {}
    for name in ("jax", "jaxlib", "numpy", "deap", "evosax", "optax", "flax", "jax-cuda12-plugin",
                 "jaxgrasp"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def finish(result: dict, path: str | None) -> dict:
    """``result`` with the machine and package versions added, written as JSON to ``path``
    (when given)."""
    import json

    result.update(machine=machine_info(), versions=package_versions())
    if path:
        with open(path, "w") as f:
            json.dump(result, f, indent=1)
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
