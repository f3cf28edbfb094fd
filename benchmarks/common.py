"""Shared helpers of the benchmarks: machine description, timing, JSON output, README tables.

Timing conventions (every benchmark uses one of the two):

- ``timed(fn)``: ``fn()`` is called once (the first call: tracing, compilation, first-call
  setup and one run) and then at least ``repeats`` more times (more, up to ``max_runs``, until
  they add up to ``min_total_s``). ``run_s`` is the median of the calls after the first,
  ``compile_s`` the first call minus that median.
- ``timed_jit(jitted, *args)``: ahead-of-time ``jitted.lower(*args).compile()`` is timed on its
  own (``compile_s``: tracing + lowering + XLA compilation), then the compiled executable is
  run once untimed (warm-up) and timed as above (``run_s`` = median).

NumPy baselines use ``timed`` with ``setup`` (an untimed call before every timed one, for
inputs a timed call would consume or mutate).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import statistics
import sys
import time
from importlib import metadata
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS_DIR = os.path.join("benchmarks", "results")
README = os.path.join(HERE, "README.md")


# ---------------------------------------------------------------------- machine
def loadavg() -> Optional[List[float]]:
    """1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(pkg: str) -> Optional[str]:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> Dict[str, Any]:
    """CPU model and core counts, accelerator name, library versions, date, load average now."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    devices = jax.devices()
    try:
        import mujoco

        mj_version = mujoco.__version__
    except ImportError:
        mj_version = None
    backend = jax.default_backend()
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cores": usable,
        "default_backend": backend,
        "accelerator": None if backend == "cpu" else devices[0].device_kind,
        "devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "mujoco": mj_version,
        "mujoco_mjx": _version("mujoco-mjx"),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "persistent_compile_cache": jax.config.jax_compilation_cache_dir,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "loadavg_at_start": loadavg(),
    }


def describe(info: Dict[str, Any]) -> str:
    """One line: 'Intel(R) Xeon(R) Processor, 2 cores, jax 0.10.2 (cpu)' (+ the GPU)."""
    s = f"{info['cpu_model']}, {info['usable_cores']} usable cores"
    if info.get("accelerator"):
        s += f", GPU {info['accelerator']}"
    s += f"; jax {info['jax']} ({info['default_backend']})"
    if info.get("mujoco"):
        s += f", mujoco {info['mujoco']}, mjx {info.get('mujoco_mjx')}"
    return s


def finish_info(info: Dict[str, Any]) -> Dict[str, Any]:
    info["loadavg_at_end"] = loadavg()
    return info


# ---------------------------------------------------------------------- timing
def _block(x):
    return jax.block_until_ready(x)


def _repeat(call: Callable[[], Any], repeats: int, min_total_s: float, max_runs: int,
            max_total_s: Optional[float], setup: Optional[Callable[[], Any]] = None) -> List[float]:
    runs: List[float] = []
    while True:
        enough = len(runs) >= repeats and (sum(runs) >= min_total_s or len(runs) >= max_runs)
        over = max_total_s is not None and len(runs) >= 1 and sum(runs) >= max_total_s
        if enough or over:
            break
        arg = setup() if setup is not None else None
        t0 = time.perf_counter()
        _block(call() if setup is None else call(arg))
        runs.append(time.perf_counter() - t0)
    return runs


def summary(runs: Sequence[float]) -> Dict[str, Any]:
    return {"run_s": statistics.median(runs), "min_s": min(runs), "max_s": max(runs), "n_runs": len(runs),
            "runs_s": [round(r, 6) for r in runs]}


def timed(fn: Callable[..., Any], repeats: int = 3, min_total_s: float = 1.0, max_runs: int = 20,
          max_total_s: Optional[float] = None, setup: Optional[Callable[[], Any]] = None) -> Dict[str, Any]:
    """First call (compile + run) and the median of at least ``repeats`` further calls.

    More calls (up to ``max_runs``) until they add up to ``min_total_s``; no new call once they
    add up to ``max_total_s`` (if given; at least one call). With ``setup``, ``fn(setup())`` is
    called and only ``fn`` is timed.
    """
    arg = setup() if setup is not None else None
    t0 = time.perf_counter()
    _block(fn() if setup is None else fn(arg))
    first = time.perf_counter() - t0
    runs = _repeat(fn, repeats, min_total_s, max_runs, max_total_s, setup)
    out = summary(runs)
    out.update(first_s=first, compile_s=max(first - out["run_s"], 0.0))
    return out


def timed_jit(jitted: Callable[..., Any], *args, repeats: int = 3, min_total_s: float = 1.0,
              max_runs: int = 20, max_total_s: Optional[float] = None,
              long_s: Optional[float] = None) -> Dict[str, Any]:
    """Ahead-of-time compile of ``jitted`` (a ``jax.jit`` function) on ``args``, then steady-state runs.

    Returns compile_s (trace + lower + compile), warmup_s (first run of the executable), run_s
    (median of the timed runs), runs_s, and ``out`` (the warm-up's result, for chaining). With
    ``long_s``, a warm-up at least that long counts as a timed run and only one more run follows
    (``warmup_counted``: True).
    """
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    result = _block(compiled(*args))
    t3 = time.perf_counter()
    long = long_s is not None and t3 - t2 >= long_s
    if long:
        runs = [t3 - t2] + _repeat(lambda: compiled(*args), 1, 0.0, 1, None)
    else:
        runs = _repeat(lambda: compiled(*args), repeats, min_total_s, max_runs, max_total_s)
    out = summary(runs)
    out.update(trace_s=t1 - t0, compile_s=t2 - t0, warmup_s=t3 - t2, warmup_counted=long, out=result)
    return out


def strip(t: Dict[str, Any]) -> Dict[str, Any]:
    """A timing dict without its non-JSON entries (``out``)."""
    return {k: v for k, v in t.items() if k != "out"}


class Budget:
    """Wall-clock budget: ``left()`` seconds remain; ``over()`` once spent."""

    def __init__(self, seconds: Optional[float]):
        self.seconds = seconds
        self.t0 = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return float("inf") if not self.seconds else self.seconds - self.elapsed()

    def over(self) -> bool:
        return self.left() <= 0


# ---------------------------------------------------------------------- MDPs
def mdp_params(task, m: int, split: str = "unlabeled") -> Dict[str, Any]:
    """m MDPs spread over a split's parameter range.

    A scalar parameter is interpolated over [min, max] of the split: in log space when it is
    positive and spans more than a factor 100 (the reacher's densities), linearly otherwise;
    vector parameters (the vision targets) are tiled. m = 1 gives the split's first value.
    """
    import jax.numpy as jnp

    base = {"labeled": task.labeled, "unlabeled": task.unlabeled, "test": task.test_sweep}[split]()
    out = {}
    for k, v in base.items():
        a = np.asarray(v, np.float64)
        if a.ndim == 1 and a.shape[0] > 1:
            lo, hi = a.min(), a.max()
            if m == 1:
                vals = a[:1]
            elif lo > 0 and hi / lo > 100:
                vals = np.geomspace(lo, hi, m)
            else:
                vals = np.linspace(lo, hi, m)
        else:
            vals = a[np.arange(m) % a.shape[0]]
        out[k] = jnp.asarray(vals, jnp.float32)
    return out


# ---------------------------------------------------------------------- output
def s3g_state_bytes(task, conf, M: int, iterations: int) -> int:
    """Estimated device bytes of one seed's S3G archives and reward-update intermediates.

    The sample archive holds ``iterations x M x N`` trajectories (obs, x, u: float32 [T, ...]),
    the proposal archive one linear-Gaussian controller per (labeled MDP) and per (iteration,
    unlabeled MDP) (gains, offsets, covariances and their factors), and the incremental log q
    update works in blocks of at most ``ioc.log_q_block_elements()`` elements (a few such arrays
    live at once), so its memory does not grow with the archive.
    """
    from s3g_jax.envs import num_mdps
    from s3g_jax.reward import ioc

    Ml = num_mdps(task.labeled())
    N, T, dX, dU = conf.s3g.num_samples, task.T, task.dX, task.dU
    samples = (iterations * M * N + Ml * conf.num_demos) * T * (int(task.dO) + dX + dU) * 4
    proposals = (Ml + iterations * M) * T * (dU * dX + dU + 3 * dU * dU) * 4
    return int(samples + proposals + 8 * ioc.log_q_block_elements() * 4)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, (np.ndarray, jax.Array)):
        return np.asarray(o).tolist()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def write_json(path: str, doc: Dict[str, Any]) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(_jsonable(doc), f, indent=1)
    return path


def finish(name: str, args, info: Dict[str, Any], t0: float, markdown: Callable[[Dict[str, Any]], str],
           section: Optional[str] = None, title: Optional[str] = None, log: Callable[[str], None] = print,
           **fields) -> Dict[str, Any]:
    """The closing block of every benchmark: the JSON document (name, machine, settings, ``fields``,
    total time), its markdown table printed, written to ``args.out`` and, unless
    ``args.no_readme``, into the README section ``section`` (default ``name``)."""
    doc = {"benchmark": name, "machine": finish_info(info),
           "settings": {k: v for k, v in vars(args).items() if k not in ("out", "no_readme")},
           **fields, "total_s": time.perf_counter() - t0}
    doc["markdown"] = markdown(doc)
    log("\n" + doc["markdown"])
    write_json(args.out, doc)
    if not args.no_readme:
        update_readme(section or name, doc["markdown"], title=title)
    log(f"\nwrote {args.out} ({doc['total_s']:.0f} s)")
    return doc


def update_readme(section: str, text: str, path: str = README, title: Optional[str] = None) -> bool:
    """Replace the text between ``<!-- section:start -->`` and ``<!-- section:end -->``.

    If the markers are missing they are appended (under ``## title``). Returns True if written.
    """
    start, end = f"<!-- {section}:start -->", f"<!-- {section}:end -->"
    body = f"{start}\n{text.strip()}\n{end}"
    doc = open(path).read() if os.path.exists(path) else ""
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if pattern.search(doc):
        doc = pattern.sub(lambda _: body, doc, count=1)
    else:
        doc = doc.rstrip() + f"\n\n## {title or section}\n\n{body}\n"
    with open(path, "w") as f:
        f.write(doc)
    return True


def md_table(headers: Sequence[str], rows: Iterable[Sequence[Any]], align: Optional[str] = None) -> str:
    """A Markdown table; ``align`` one character per column ('l' or 'r', default: first l, rest r)."""
    headers = list(headers)
    align = align or ("l" + "r" * (len(headers) - 1))
    sep = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(sep) + "|"]
    for r in rows:
        lines.append("| " + " | ".join("" if v is None else str(v) for v in r) + " |")
    return "\n".join(lines)


def fmt_s(s: Optional[float]) -> str:
    """Seconds as a short string: '0.84 ms', '12.3 ms', '1.25 s', '85 s'."""
    if s is None or (isinstance(s, float) and not np.isfinite(s)):
        return "n/a"
    if s < 0:
        return "-" + fmt_s(-s)
    if s < 1e-3:
        return f"{s * 1e6:.0f} us"
    if s < 1e-2:
        return f"{s * 1e3:.2f} ms"
    if s < 1.0:
        return f"{s * 1e3:.1f} ms"
    if s < 10.0:
        return f"{s:.2f} s"
    return f"{s:.0f} s"


def fmt_x(r: Optional[float]) -> str:
    if r is None or not np.isfinite(r):
        return "n/a"
    return f"{r:.1f}x" if r < 100 else f"{r:.0f}x"


def machine_line(info: Dict[str, Any]) -> str:
    """The machine sentence under a README table."""
    s = f"Machine: {info['cpu_model']}, {info['usable_cores']} cores"
    if info.get("accelerator"):
        s += f", GPU {info['accelerator']}"
    la = info.get("loadavg_at_start")
    le = info.get("loadavg_at_end")
    s += f"; jax {info['jax']} ({info['default_backend']})"
    if info.get("mujoco"):
        s += f", mujoco {info['mujoco']}, mujoco-mjx {info.get('mujoco_mjx')}"
    if la:
        s += f"; load average (1/5/15 min) {la[0]:.2f}/{la[1]:.2f}/{la[2]:.2f} at start"
    if le:
        s += f", {le[0]:.2f}/{le[1]:.2f}/{le[2]:.2f} at end"
    s += f"; {info['date']}."
    return s


def add_common_args(ap, default_out: str, tasks: Sequence[str], repeats: int = 3):
    ap.add_argument("--tasks", nargs="+", default=list(tasks), help="task names (or 'all')")
    ap.add_argument("--repeats", type=int, default=repeats, help="timed calls at least (median reported)")
    ap.add_argument("--out", default=default_out, help="JSON output file")
    ap.add_argument("--no-readme", action="store_true", help="do not update benchmarks/README.md")
    return ap


def resolve_tasks(tasks: Sequence[str]) -> List[str]:
    if list(tasks) == ["all"]:
        import experiments

        return list(experiments.TASKS)
    return list(tasks)
