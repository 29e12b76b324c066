"""Small shared helpers for the benchmark scripts: timing, tables, and docs/benchmarks.md.

Benchmarks report ratios measured side by side in one run (the machine is shared and noisy):
every timing here is a median over repeats, taken after warm-up, interleaved with its baseline.
"""
from __future__ import annotations

import datetime as _dt
import platform
import re
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
BENCH_DOC = ROOT / "docs" / "benchmarks.md"


def sync(device: torch.device | str | None = None) -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timeit(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1,
           min_time: float = 0.0) -> tuple[float, float]:
    """Median and interquartile spread (seconds) of ``fn()`` over ``repeats`` runs."""
    for _ in range(warmup):
        fn()
    sync()
    times = []
    t_total = 0.0
    while len(times) < repeats or t_total < min_time:
        t0 = time.perf_counter()
        fn()
        sync()
        dt = time.perf_counter() - t0
        times.append(dt)
        t_total += dt
        if len(times) >= 10 * repeats:
            break
    times.sort()
    q1 = times[len(times) // 4]
    q3 = times[(3 * len(times)) // 4]
    return statistics.median(times), q3 - q1


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def fmt(v: object) -> str:
        if isinstance(v, float):
            if v == 0 or 1e-3 <= abs(v) < 1e5:
                return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
            return f"{v:.2e}"
        return str(v)

    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(out)


def env_line() -> str:
    return (
        f"{_dt.date.today().isoformat()}, torch {torch.__version__}, {platform.machine()}, "
        f"{torch.get_num_threads()} threads, device "
        + (torch.cuda.get_device_name() if torch.cuda.is_available() else "CPU")
    )


def write_section(name: str, markdown: str, path: Path = BENCH_DOC) -> Path:
    """Replace (or append) the section ``name`` of docs/benchmarks.md, between markers.

    Each benchmark script owns one section, so several scripts can update the file
    independently.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ("# svblur benchmarks\n\nEach section is written by the script it names; ratios are measured side by "
              "side in one run.\n")
    text = path.read_text() if path.exists() else header
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n{markdown.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)
    return path


def settle_allocator(device: torch.device) -> None:
    """Put glibc's allocator in the state of a process that has already freed a large tensor.

    glibc serves allocations above its *mmap threshold* (128 KiB in a young process) by ``mmap``
    and returns them on free, so every call of a young process faults its buffers in afresh; the
    threshold rises to the size of each larger mmapped block freed (up to 32 MiB), and the heap is
    trimmed only beyond twice that. Without this the first row of a run is timed in the young
    state and every later row in the settled one (measured: 512², grid 8, K 15 at 7.2× the floor
    as the first row, 3.7× as the second, parent alike). A training loop or any process that has
    freed a > 32 MiB tensor is in the settled state."""
    if device.type != "cpu":
        return
    t = torch.empty(31 * 2**18)  # 31 MiB: just under glibc's 32 MiB ceiling of the dynamic threshold
    t.fill_(0)
    del t
