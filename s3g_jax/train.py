"""The outer loop: compiled iterations, checkpoints, metrics, progress. The only module with I/O.

    result = train.train("reacher_mass", "s3g", out_dir="runs/reacher_s3g")
    result = train.load_run("runs/reacher_s3g")        # the latest checkpoint, no training

Layout of ``out_dir``:
  config.json        the run: task, method, seed and experiment config (checked on resume)
  metrics.jsonl      one JSON line per iteration
  checkpoints/       orbax checkpoints of the whole training state after every iteration
                     (the last ``keep``), each with a manifest of its files' sizes and hashes
  eval.json          success over the labeled / unlabeled / test MDPs after training
  learning_curve.png cost and success per iteration
  tensorboard/       TensorBoard event files (``tensorboard=True``)
  rl/                the RL run that S3G and regression start from (itself resumable)

Metrics leave the compiled step as a pytree and are copied to the host here, after
the step returns, never inside it. A step whose metrics hold a non-finite quantity is
not checkpointed: the run stops with ``methods.TrainingDiverged`` and the previous
checkpoint stays the newest.

Resuming restores the newest checkpoint whose files match its manifest and that orbax
can read (an unreadable one is reported and skipped, and removed with every newer one);
a resumed run ends bit-identical to an uninterrupted one on the same machine.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import shutil
import socket
import struct
import sys
import time
import typing
from collections import OrderedDict
from typing import Optional

import jax
import numpy as np

from s3g_jax import evaluate as evaluate_lib
from s3g_jax import parallel
from s3g_jax.algo import mdgps, methods


class CheckpointError(RuntimeError):
    """A run directory cannot be resumed or loaded (incompatible config, no readable checkpoint)."""


NoDemonstrations = methods.NoDemonstrations


MANIFEST = "s3g_manifest.json"
TIMING_KEYS = ("seconds", "compile_seconds")


# ---------------------------------------------------------------------- configs
def config_to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def config_from_dict(base, values: dict):
    """``base`` (an experiment config dataclass) with the fields of ``values`` (its JSON form)."""

    def build(dc, vals):
        hints = typing.get_type_hints(type(dc))
        kw = {}
        for f in dataclasses.fields(dc):
            cur = getattr(dc, f.name)
            v = vals.get(f.name, cur) if isinstance(vals, dict) else cur
            if dataclasses.is_dataclass(cur):
                v = build(cur, v if isinstance(v, dict) else {})
            elif isinstance(v, list):
                v = tuple(v)
            elif hints.get(f.name) is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            kw[f.name] = v
        return dataclasses.replace(dc, **kw)

    return build(base, values)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_diff(old: dict, new: dict) -> list:
    """``["key: old -> new", ...]`` for the dotted keys that differ."""
    a, b = _flat(old), _flat(new)
    return [f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def complete_config(task_name: str, values: dict) -> dict:
    """A saved config's JSON form with the fields it lacks (added to the library after the run
    was made) filled in with the task's defaults, which is what the run used."""
    return config_to_dict(config_from_dict(_default_config(task_name), values))


def _default_config(task_name: str):
    from s3g_jax import registry

    return registry.config(task_name)


def _jsonable(v):
    a = np.asarray(v)
    if a.dtype == bool:
        a = a.astype(float)
    return a.tolist() if a.ndim else a.item()


# ---------------------------------------------------------------------- progress and metrics
class Progress:
    """A one-line live progress display (stderr), updated after every iteration."""

    def __init__(self, label: str, total: int, enabled: bool = True, stream=None):
        self.label, self.total, self.enabled = label, total, enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, i: int, row: dict) -> None:
        if not self.enabled:
            return
        done = i + 1
        width = 20
        fill = int(width * done / self.total)
        bar = "#" * fill + "-" * (width - fill)
        parts = [f"{self.label} [{bar}] {done}/{self.total}", f"samples {row['samples']}"]
        for key, name in (("success_train", "succ"), ("cost", "cost"), ("true_cost", "true cost"),
                          ("reward_corr", "corr")):
            if key in row and row[key] is not None:
                parts.append(f"{name} {row[key]:.3g}")
        parts.append(f"{row['seconds']:.2f}s/it")
        if row.get("compile_seconds"):
            parts.append(f"(compile {row['compile_seconds']:.1f}s)")
        line = "  ".join(parts)
        end = "" if self.tty and done < self.total else "\n"
        self.stream.write(("\r" if self.tty else "") + line + end)
        self.stream.flush()


def _summary_row(i: int, metrics: dict, samples: int, seconds: float, compile_seconds: float) -> dict:
    row = {"iteration": i, "samples": samples, "seconds": seconds, "compile_seconds": compile_seconds}
    for k in ("cost", "true_cost", "s_step_loss", "ioc_loss", "ioc_nll", "ioc_ess", "ioc_demo_share"):
        if k in metrics:
            row[k] = float(np.asarray(metrics[k]))
    row["success_train"] = float(np.mean(metrics["success"]))
    for k in ("kl", "kl_bound", "eta", "step_mult", "cstep_converged"):
        if k in metrics:
            row[k] = _jsonable(metrics[k])
    return row


def non_finite(metrics: dict) -> list:
    """Names of the non-finite quantities of one iteration's host metrics ([] if all finite)."""
    bad = [k for k, v in metrics.items()
           if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.all(np.isfinite(np.asarray(v)))]
    if not bool(np.all(np.asarray(metrics.get("finite", True)))) and not bad:
        bad = ["policy, controller or reward parameters"]
    return bad


def _read_metrics(path: str) -> list:
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:  # a line cut by an interruption
                    break
    return rows


def _write_metrics(path: str, rows: list) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------- TensorBoard
def _crc32c_table():
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC_TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field_bytes(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


class EventWriter:
    """Scalars in TensorBoard's event-file format (TFRecord-framed ``Event`` protos), with
    no dependency: ``events.out.tfevents.<time>.<host>`` in ``logdir``."""

    def __init__(self, logdir: str):
        os.makedirs(logdir, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.s3g"
        self.path = os.path.join(logdir, name)
        self.f = open(self.path, "ab")
        self._write(self._event(0, _field_bytes(3, b"brain.Event:2")))

    @staticmethod
    def _event(step: int, body: bytes) -> bytes:
        return b"\x09" + struct.pack("<d", time.time()) + b"\x10" + _varint(int(step)) + body

    def _write(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        self.f.write(header + struct.pack("<I", _masked_crc(header)) + data + struct.pack("<I", _masked_crc(data)))

    def scalar(self, tag: str, value: float, step: int) -> None:
        val = _field_bytes(1, tag.encode()) + b"\x15" + struct.pack("<f", float(value))
        self._write(self._event(step, _field_bytes(5, _field_bytes(1, val))))

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def read_events(path: str) -> list:
    """``[(step, tag, value), ...]`` of the scalars in an event file (CRCs checked)."""
    out = []
    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while pos < len(data):
        (n,) = struct.unpack_from("<Q", data, pos)
        if struct.unpack_from("<I", data, pos + 8)[0] != _masked_crc(data[pos:pos + 8]):
            raise ValueError(f"{path}: bad length checksum at byte {pos}")
        rec = data[pos + 12:pos + 12 + n]
        if struct.unpack_from("<I", data, pos + 12 + n)[0] != _masked_crc(rec):
            raise ValueError(f"{path}: bad data checksum at byte {pos}")
        pos += 16 + n
        step, tags = 0, []
        for num, val in _proto_fields(rec):
            if num == 2:
                step = val
            elif num == 5:
                for vnum, vbytes in _proto_fields(val):
                    if vnum == 1:
                        d = dict(_proto_fields(vbytes))
                        tags.append((d[1].decode(), struct.unpack("<f", d[2])[0]))
        out += [(step, t, v) for t, v in tags]
    return out


def _proto_fields(buf: bytes):
    pos = 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        num, wire = key >> 3, key & 7
        if wire == 0:
            val, pos = _read_varint(buf, pos)
        elif wire == 1:
            val, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            n, pos = _read_varint(buf, pos)
            val, pos = buf[pos:pos + n], pos + n
        elif wire == 5:
            val, pos = buf[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        yield num, val


def _read_varint(buf: bytes, pos: int):
    shift = result = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return result, pos


# ---------------------------------------------------------------------- checkpoints
def _file_digest(path: str) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _step_files(step_dir: str) -> dict:
    files = {}
    for root, _, names in os.walk(step_dir):
        for n in names:
            p = os.path.join(root, n)
            rel = os.path.relpath(p, step_dir)
            if rel != MANIFEST:
                files[rel] = [os.path.getsize(p), _file_digest(p)]
    return files


class _Checkpoints:
    """The whole training state after every iteration, the last ``keep`` kept (orbax), each
    step directory with a manifest of its files (size and hash) written after orbax's commit."""

    def __init__(self, directory: str, keep: int = 3):
        import orbax.checkpoint as ocp

        self.ocp = ocp
        self.directory = os.path.abspath(directory)
        self.keep = keep
        self.manager = None

    def _open(self):
        if self.manager is None:
            ocp = self.ocp
            self.manager = ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=self.keep, create=True,
                                                                     enable_async_checkpointing=False))
        return self.manager

    def steps(self) -> list:
        """The step directories on disk (complete or not), oldest first."""
        if not os.path.isdir(self.directory):
            return []
        return sorted(int(n) for n in os.listdir(self.directory)
                      if n.isdigit() and os.path.isdir(os.path.join(self.directory, n)))

    def save(self, step: int, state) -> None:
        m = self._open()
        m.save(step, args=self.ocp.args.StandardSave(state))
        m.wait_until_finished()
        step_dir = os.path.join(self.directory, str(step))
        manifest = {"step": step, "files": _step_files(step_dir)}
        tmp = os.path.join(step_dir, MANIFEST + ".tmp")
        with open(tmp, "w") as f:
            json.dump(manifest, f)
        os.replace(tmp, os.path.join(step_dir, MANIFEST))

    def _verify(self, step: int) -> None:
        step_dir = os.path.join(self.directory, str(step))
        path = os.path.join(step_dir, MANIFEST)
        if not os.path.exists(path):
            raise CheckpointError("its manifest is missing (the save did not complete)")
        with open(path) as f:
            try:
                expected = json.load(f)["files"]
            except (json.JSONDecodeError, KeyError):
                raise CheckpointError("its manifest is unreadable") from None
        for rel, (size, digest) in expected.items():
            p = os.path.join(step_dir, rel)
            if not os.path.exists(p):
                raise CheckpointError(f"file {rel} is missing")
            if os.path.getsize(p) != size:
                raise CheckpointError(f"file {rel} has {os.path.getsize(p)} bytes, {size} were written")
            if _file_digest(p) != digest:
                raise CheckpointError(f"file {rel} differs from what was written")

    def restore_latest(self, abstract, warn=None):
        """(step, state) of the newest intact checkpoint.

        ``abstract``: the state's structure with ``jax.ShapeDtypeStruct`` leaves. A partial
        or corrupt checkpoint is reported on ``warn`` and skipped; it and every newer step
        directory are removed, so training continues from the restored step.
        """
        warn = warn or sys.stderr
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        bad = []
        for step in reversed(steps):
            try:
                self._verify(step)
                state = self._open().restore(step, args=self.ocp.args.StandardRestore(abstract))
                got = jax.tree.structure(state)
                if got != jax.tree.structure(abstract):
                    raise CheckpointError(f"it holds a different state structure ({got})")
            except Exception as e:  # a partial or corrupt checkpoint: fall back to the previous one
                msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
                older = [s for s in steps if s < step]
                then = f"falling back to checkpoint {older[-1]}" if older else "no older checkpoint is left"
                print(f"warning: checkpoint {step} in {self.directory} is unreadable ({msg}); {then}",
                      file=warn)
                bad.append(step)
                continue
            self._remove(s for s in steps if s > step)
            return step, state
        raise CheckpointError(f"no readable checkpoint in {self.directory} (tried steps "
                              f"{', '.join(map(str, reversed(steps)))}); start afresh with --overwrite")

    def _remove(self, steps) -> None:
        steps = list(steps)
        for s in steps:
            shutil.rmtree(os.path.join(self.directory, str(s)), ignore_errors=True)
        if steps and self.manager is not None:
            self.manager.close()
            self.manager = None

    def close(self):
        if self.manager is not None:
            self.manager.close()
            self.manager = None


def _abstract(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), tree)


# ---------------------------------------------------------------------- run directories
def _read_meta(out_dir: str) -> Optional[dict]:
    path = os.path.join(out_dir, "config.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError:
            raise CheckpointError(f"{path} is not valid JSON; use a new --out directory or --overwrite") from None


def _check_config(out_dir: str, meta: dict, resume: bool) -> None:
    old = _read_meta(out_dir)
    if resume and old is not None:
        what = {k: old.get(k) for k in ("task", "method", "seed")}
        now = {k: meta[k] for k in ("task", "method", "seed")}
        diff = [f"{k}: {what[k]!r} -> {now[k]!r}" for k in what if what[k] != now[k]]
        diff += config_diff(complete_config(meta["task"], old.get("config", {})), meta["config"])
        if diff:
            shown = "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else "")
            raise CheckpointError(
                f"cannot resume {out_dir}: its checkpoints come from an incompatible config ({shown}). "
                f"Resume with the same settings, start afresh with --overwrite, or use another --out")
    tmp = os.path.join(out_dir, "config.json.tmp")
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(tmp, os.path.join(out_dir, "config.json"))


def _clear(out_dir: str) -> None:
    for name in ("checkpoints", "tensorboard", "rl"):
        shutil.rmtree(os.path.join(out_dir, name), ignore_errors=True)
    for name in ("metrics.jsonl", "eval.json", "learning_curve.png", "config.json"):
        p = os.path.join(out_dir, name)
        if os.path.exists(p):
            os.remove(p)


# Trainers (and so their compiled iterations) shared by the runs of one process: a resumed
# or repeated run of the same task, method, config and seed is not compiled again.
_TRAINERS: "OrderedDict[tuple, methods.Trainer]" = OrderedDict()
_TRAINER_CACHE_SIZE = 8


def _build(task_name, method, config, seed, rl_result) -> methods.Trainer:
    return methods.build(task_name, method, config, seed, rl_result)


def _trainer(task_name, method, config, seed, rl_result) -> methods.Trainer:
    from s3g_jax import envs

    if rl_result is not None:  # depends on the RL run's state: not shared
        return _build(task_name, method, config, seed, rl_result)
    try:
        key = (task_name, id(envs.make(task_name)), method, config, seed)
        hash(key)
    except TypeError:
        return _build(task_name, method, config, seed, rl_result)
    if key in _TRAINERS:
        _TRAINERS.move_to_end(key)
        return _TRAINERS[key]
    trainer = _build(task_name, method, config, seed, rl_result)
    _TRAINERS[key] = trainer
    while len(_TRAINERS) > _TRAINER_CACHE_SIZE:
        _TRAINERS.popitem(last=False)
    return trainer


def clear_trainer_cache() -> None:
    _TRAINERS.clear()


def _initial_state(trainer: methods.Trainer):
    """The fresh state, built by one compiled call (op-by-op it compiles hundreds of kernels)."""
    init = jax.jit(trainer.init_fn)
    # Committed like the step's outputs and restored checkpoints: one compiled step for all.
    return mdgps.commit(init(jax.random.PRNGKey(trainer.seed)))


def _needs_rl(method: str, config) -> bool:
    return method in ("s3g", "regression") or (method == "oracle" and config.init_from_rl)


def _open_run(task_name, method, config, seed, out_dir, resume, overwrite, rl_result, keep):
    """Check and (re)write ``out_dir``'s config.json; its checkpoints and the RL run's directory."""
    os.makedirs(out_dir, exist_ok=True)
    ckpt = _Checkpoints(os.path.join(out_dir, "checkpoints"), keep)
    if overwrite:
        _clear(out_dir)
    elif not resume and (ckpt.steps() or os.path.exists(os.path.join(out_dir, "metrics.jsonl"))):
        raise CheckpointError(f"{out_dir} holds an earlier run: pass --resume to continue it, --overwrite to "
                              f"start afresh, or use another --out")

    from s3g_jax import registry

    meta = {"task": task_name, "method": method, "seed": seed, "config": config_to_dict(config)}
    if registry.source(task_name):
        meta["source"] = registry.source(task_name)
    rl_dir = None
    if _needs_rl(method, config):
        rl_dir = os.path.join(out_dir, "rl") if rl_result is None else getattr(rl_result, "run_dir", None)
        if rl_dir is not None:
            meta["rl_dir"] = os.path.relpath(os.path.abspath(rl_dir), os.path.abspath(out_dir))
    _check_config(out_dir, meta, resume)
    return ckpt, rl_dir


def _start_state(trainer, ckpt, metrics_path, resume):
    """(first iteration to run, state, metrics history) of a fresh or resumed run."""
    start, state = 0, None
    if resume and ckpt.steps():
        abstract = _abstract(jax.eval_shape(trainer.init))
        start, state = ckpt.restore_latest(abstract)
        history = [r for r in _read_metrics(metrics_path) if r["iteration"] < start]
        _write_metrics(metrics_path, history)
    else:
        history = []
        if os.path.exists(metrics_path):
            os.remove(metrics_path)
    state = _initial_state(trainer) if state is None else mdgps.commit(state)
    return start, state, history


def _samples_per_iteration(trainer, method) -> int:
    return parallel.policy_algo(trainer.algo).M * trainer.config.part(method).num_samples


def _check_finite(run: dict, i: int, host: dict) -> None:
    """Raise ``TrainingDiverged`` if one iteration's host metrics hold a non-finite quantity."""
    bad = non_finite(host)
    if bad:
        kept = (f"the last good checkpoint (after iteration {i}) is kept in {run['ckpt'].directory}"
                if i > 0 else "no checkpoint was written")
        raise methods.TrainingDiverged(
            f"{run['label']}: training diverged at iteration {i + 1} of {run['iterations']}: non-finite "
            f"{', '.join(bad)}; {kept}. Try a smaller step (kl_step) or different settings")


def _record(run: dict, i: int, host: dict, state, elapsed: float, compile_s: float) -> dict:
    """Checkpoint ``state`` after iteration ``i`` and log its metrics row (``host``, checked finite).

    ``run``: label, method, iterations, ckpt, metrics_path, history, writer, per_iter.
    ``state`` None: the checkpoint was written already (``_save_seeds``); only the row is logged.
    """
    if state is not None:
        run["ckpt"].save(i + 1, state)
    row = _summary_row(i, host, (i + 1) * run["per_iter"], elapsed, compile_s)
    with open(run["metrics_path"], "a") as f:
        f.write(json.dumps(row) + "\n")
    run["history"].append(row)
    writer = run["writer"]
    if writer is not None:
        for k, v in row.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "iteration":
                writer.scalar(f"{run['method']}/{k}", v, i + 1)
        writer.flush()
    return row


def _finish(trainer, method, config, seed, out_dir, state, history, start, end, ran, evaluate):
    """The run's result; after the last iteration, its evaluation (eval.json) and learning curve."""
    result = methods.RunResult(method, trainer.task, seed, trainer, state, history)
    result.run_dir = out_dir
    result.iterations_done = max(start, end)
    eval_path = os.path.join(out_dir, "eval.json")
    if evaluate and end == trainer.iterations and (ran or not os.path.exists(eval_path)):
        write_eval(out_dir, evaluate_run(result))
        plot_learning_curve(history, os.path.join(out_dir, "learning_curve.png"),
                            f"{trainer.task.name} / {method}")
    return result


def evaluate_run(result: methods.RunResult, rollouts: Optional[int] = None, key_seed: Optional[int] = None) -> dict:
    """Success of a run's final policy in its task's labeled, unlabeled and test-sweep MDPs, as a
    finished run is evaluated for its eval.json (``evaluate.evaluate``): the method's physics
    backend and noise settings, the config's noise mode, ``rollouts`` rollouts per MDP (default the
    config's ``eval_rollouts``), the key PRNGKey(``key_seed``) (default 10_000 + the run's seed)."""
    config = result.trainer.config
    part = config.part(result.method)
    key = jax.random.PRNGKey(10_000 + result.seed if key_seed is None else key_seed)
    return evaluate_lib.evaluate(result.task, result.policy, key, rollouts or config.eval_rollouts,
                                 backend=part.backend, smooth_noise=part.smooth_noise, noise=config.eval_noise)


def _check_train_args(task_name, method, config, stop_after):
    methods._check_method(method)
    if config is None:
        config = _default_config(task_name)
    config.validate()
    if stop_after is not None and stop_after < 0:
        raise ValueError(f"stop_after must be >= 0, got {stop_after}")
    return config


def train(task_name: str, method: str, config=None, seed: int = 0, out_dir: Optional[str] = None,
          resume: bool = False, progress: bool = True, tensorboard: bool = False, keep: int = 3,
          stop_after: Optional[int] = None, evaluate: bool = True, rl_result=None,
          overwrite: bool = False) -> methods.RunResult:
    """Train ``method`` on ``task_name``; with ``out_dir``, checkpoint, log and evaluate there.

    config: the experiment config (default: the task's, ``registry.config``).
    resume: continue from the newest intact checkpoint in ``out_dir`` (the config must match).
    overwrite: start afresh in an ``out_dir`` that holds an earlier run (else that is an error).
    stop_after: stop once this many iterations are done (a resumable partial run).
    rl_result: the RL run that regression / S3G (and an oracle started from RL) build on;
      default: trained (or resumed) in ``out_dir/rl``.

    Raises ``CheckpointError`` (incompatible or unreadable run directory) and
    ``methods.TrainingDiverged`` (a non-finite quantity; the last good checkpoint is kept).
    """
    config = _check_train_args(task_name, method, config, stop_after)
    if out_dir is None:
        return methods.run(task_name, method, config, seed, rl_result)
    ckpt, rl_dir = _open_run(task_name, method, config, seed, out_dir, resume, overwrite, rl_result, keep)
    if _needs_rl(method, config) and rl_result is None:
        rl_result = train(task_name, "rl", config, seed, rl_dir, resume=resume, progress=progress,
                          tensorboard=tensorboard, keep=keep, evaluate=evaluate)

    trainer = _trainer(task_name, method, config, seed, rl_result)
    metrics_path = os.path.join(out_dir, "metrics.jsonl")
    start, state, history = _start_state(trainer, ckpt, metrics_path, resume)
    writer = EventWriter(os.path.join(out_dir, "tensorboard")) if tensorboard else None
    label = f"{task_name}/{method} seed {seed}"
    bar = Progress(label, trainer.iterations, progress)
    run = {"label": label, "method": method, "iterations": trainer.iterations, "ckpt": ckpt,
           "metrics_path": metrics_path, "history": history, "writer": writer,
           "per_iter": _samples_per_iteration(trainer, method)}
    end = trainer.iterations if stop_after is None else min(trainer.iterations, stop_after)
    ran = 0
    try:
        for i in range(start, end):
            t0 = time.perf_counter()
            new_state, metrics = trainer.step(state)
            host = jax.device_get(metrics)
            elapsed = time.perf_counter() - t0
            compile_s = elapsed if i == start else 0.0  # the first call of this process compiles
            _check_finite(run, i, host)
            row = _record(run, i, host, new_state, elapsed, compile_s)
            state = new_state
            bar.update(i, row)
            ran += 1
    finally:
        ckpt.close()
        if writer is not None:
            writer.close()
    return _finish(trainer, method, config, seed, out_dir, state, history, start, end, ran, evaluate)


def train_seeds(task_name: str, method: str, config=None, seeds=(0, 1, 2), out_dirs=None,
                resume: bool = False, progress: bool = True, keep: int = 3, stop_after: Optional[int] = None,
                evaluate: bool = True, rl_results=None, overwrite: bool = False) -> list:
    """``train`` for several seeds of one method at once: ONE compiled program steps them all.

    Each seed's state is built as ``train`` builds it (its own PRNG key, network seed, RL run,
    demonstrations), the S states are stacked on a leading axis, and every iteration is
    ``jax.vmap`` of the method's iteration (``parallel.seeds_iteration``): one compilation and
    one program instead of S. Each seed keeps its own run directory (``out_dirs[i]``, the layout
    of ``train``, loadable by ``load_run``) with its checkpoints, metrics and evaluation. The
    values agree with S separate runs up to float32 rounding (batched reductions may add in
    another order), so long runs are statistically, not bitwise, the same.

    Every method batches: what differs between seeds (the vision reward's frozen RL features
    included, read from the seed's own frozen policy trunk) lives in the stacked states.
    rl_results: the seeds' RL runs (default: trained, batched, in ``out_dirs[i]/rl``).
    Resuming needs every seed's newest checkpoint at the same iteration. A seed whose RL policy
    left no demonstrations (``methods.NoDemonstrations``) does not stop the others: they are
    trained, then the error names it.
    Returns the seeds' ``RunResult``s.
    """
    config = _check_train_args(task_name, method, config, stop_after)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("train_seeds: seeds is empty; pass at least one seed")
    if out_dirs is None or len(out_dirs) != len(seeds):
        raise ValueError(f"train_seeds: pass one out_dir per seed ({len(seeds)} seeds, "
                         f"{None if out_dirs is None else len(out_dirs)} out_dirs)")
    if rl_results is not None and len(rl_results) != len(seeds):
        raise ValueError(f"train_seeds: pass one rl_result per seed ({len(seeds)} seeds, {len(rl_results)} given)")
    opened = [_open_run(task_name, method, config, s, d, resume, overwrite,
                        None if rl_results is None else rl_results[k], keep)
              for k, (s, d) in enumerate(zip(seeds, out_dirs))]
    if _needs_rl(method, config) and rl_results is None:
        rl_results = train_seeds(task_name, "rl", config, seeds, [rl_dir for _, rl_dir in opened], resume=resume,
                                 progress=progress, keep=keep, evaluate=evaluate)
    rls = [None] * len(seeds) if rl_results is None else list(rl_results)

    def alone(k):  # seed k by ``train``
        return train(task_name, method, config, seeds[k], out_dirs[k], resume=True, progress=progress, keep=keep,
                     stop_after=stop_after, evaluate=evaluate, rl_result=rls[k])

    if len(seeds) == 1:
        opened[0][0].close()
        return [alone(0)]
    built, missing = {}, []
    for k, s in enumerate(seeds):
        try:
            built[k] = _trainer(task_name, method, config, s, rls[k])
        except methods.NoDemonstrations as e:  # the other seeds go on; this one is reported at the end
            missing.append(e)
    ks = sorted(built)
    for k in range(len(seeds)):  # checkpoints not handed to the batched loop (which closes its own)
        if len(ks) < 2 or k not in built:
            opened[k][0].close()
    if len(ks) > 1:
        trained = _train_batched(task_name, method, config, [seeds[k] for k in ks], [out_dirs[k] for k in ks],
                                 [built[k] for k in ks], [opened[k][0] for k in ks], resume, progress,
                                 stop_after, evaluate)
    else:
        trained = [alone(k) for k in ks]
    if missing:
        raise methods.NoDemonstrations("; ".join(map(str, missing))
                                       + (f" (seeds {[seeds[k] for k in ks]} were trained)" if ks else ""))
    return trained


SAVE_THREADS = 8
"""Threads writing the seeds' checkpoints of one batched iteration at once (``_save_seeds``)."""


def _save_seeds(pool, runs: list, i: int, stacked) -> None:
    """Write every seed's checkpoint after iteration ``i``, the seeds' saves side by side.

    ``stacked``: the host copy of the batched state (leading seed axis). Each seed has its own
    checkpoint directory and manager, and the writes and hashes wait on files, not on Python,
    so the saves overlap; any error of one is raised here, after all have ended.
    """
    def save(k):
        runs[k]["ckpt"].save(i + 1, jax.tree.map(lambda a: np.asarray(a[k]), stacked))

    futures = [pool.submit(save, k) for k in range(len(runs))]
    concurrent.futures.wait(futures)
    for f in futures:
        f.result()


def _train_batched(task_name, method, config, seeds, out_dirs, trainers, ckpts, resume, progress, stop_after,
                   evaluate) -> list:
    """The loop of ``train_seeds`` over S >= 2 seeds whose ``trainers`` share one iteration."""
    paths = [os.path.join(d, "metrics.jsonl") for d in out_dirs]
    starts, states, histories = zip(*[_start_state(t, ckpt, p, resume)
                                      for t, ckpt, p in zip(trainers, ckpts, paths)])
    if len(set(starts)) > 1:
        for ckpt in ckpts:
            ckpt.close()
        raise CheckpointError(
            f"cannot resume seeds {seeds} of {task_name}/{method} together: their newest checkpoints are after "
            f"iterations {list(starts)}; resume them one by one (train, or the table without --batch-seeds)")
    start = starts[0]
    state = mdgps.commit(parallel.stack_seeds(states))
    step = parallel.seeds_iteration(trainers[0].algo)
    label = f"{task_name}/{method} seeds {','.join(map(str, seeds))}"
    bar = Progress(label, trainers[0].iterations, progress)
    runs = [{"label": f"{task_name}/{method} seed {s}", "method": method, "iterations": t.iterations,
             "ckpt": ckpt, "metrics_path": p, "history": h, "writer": None,
             "per_iter": _samples_per_iteration(t, method)}
            for s, t, ckpt, p, h in zip(seeds, trainers, ckpts, paths, histories)]
    end = trainers[0].iterations if stop_after is None else min(trainers[0].iterations, stop_after)
    ran = 0
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=min(len(runs), SAVE_THREADS))
    try:
        for i in range(start, end):
            t0 = time.perf_counter()
            new_state, metrics = step(state)
            host = jax.device_get(metrics)
            elapsed = time.perf_counter() - t0
            compile_s = elapsed if i == start else 0.0
            hosts = [parallel.select_seed(host, k) for k in range(len(runs))]
            for run, h in zip(runs, hosts):  # every seed checked before any is checkpointed
                _check_finite(run, i, h)
            _save_seeds(pool, runs, i, jax.device_get(new_state))
            rows = [_record(run, i, h, None, elapsed, compile_s) for run, h in zip(runs, hosts)]
            state = new_state
            bar.update(i, {**rows[0], "success_train": float(np.mean([r["success_train"] for r in rows]))})
            ran += 1
    finally:
        pool.shutdown()
        for ckpt in ckpts:
            ckpt.close()
    return [_finish(t, method, config, s, d, mdgps.commit(parallel.select_seed(state, k)), run["history"], start,
                    end, ran, evaluate)
            for k, (t, s, d, run) in enumerate(zip(trainers, seeds, out_dirs, runs))]


def write_eval(out_dir: str, ev: dict) -> None:
    tmp = os.path.join(out_dir, "eval.json.tmp")
    with open(tmp, "w") as f:
        json.dump({k: _jsonable(v) for k, v in ev.items()}, f, indent=1)
    os.replace(tmp, os.path.join(out_dir, "eval.json"))


def read_run_meta(run_dir: str) -> dict:
    """The ``config.json`` of a run directory (its task's module or file loaded if needed)."""
    meta = _read_meta(run_dir)
    if meta is None:
        raise CheckpointError(f"{run_dir} is not a run directory (no config.json): pass the --out of an `s3g run`")
    from s3g_jax import envs, registry

    if meta["task"] not in envs.names() and meta.get("source"):
        registry.load(meta["source"])
    if meta["task"] not in envs.names():
        raise CheckpointError(f"{run_dir}: task {meta['task']!r} is not registered; pass the module or file "
                              f"that registers it with --import")
    return meta


def load_run(run_dir: str, rl_result=None) -> methods.RunResult:
    """The trained state of a run directory (its newest intact checkpoint), without training."""
    meta = read_run_meta(run_dir)
    task_name, method, seed = meta["task"], meta["method"], meta["seed"]
    config = config_from_dict(_default_config(task_name), meta["config"])
    if config_to_dict(config) != complete_config(task_name, meta["config"]):
        diff = config_diff(complete_config(task_name, meta["config"]), config_to_dict(config))
        raise CheckpointError(f"{run_dir}: its config cannot be rebuilt ({'; '.join(diff[:4])})")
    if _needs_rl(method, config) and rl_result is None:
        rl_result = load_run(os.path.normpath(os.path.join(run_dir, meta.get("rl_dir", "rl"))))
    trainer = _trainer(task_name, method, config, seed, rl_result)
    ckpt = _Checkpoints(os.path.join(run_dir, "checkpoints"))
    if not ckpt.steps():
        raise CheckpointError(f"{run_dir} has no checkpoint yet (no iteration finished)")
    try:
        step, state = ckpt.restore_latest(_abstract(jax.eval_shape(trainer.init)))
    finally:
        ckpt.close()
    history = [r for r in _read_metrics(os.path.join(run_dir, "metrics.jsonl")) if r["iteration"] < step]
    result = methods.RunResult(method, trainer.task, seed, trainer, mdgps.commit(state), history)
    result.run_dir = run_dir
    result.iterations_done = step
    return result


def plot_learning_curve(history: list, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] + 1 for r in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    key = "true_cost" if history and all("true_cost" in r for r in history) else "cost"
    ax[0].plot(it, [r.get(key, np.nan) for r in history], "o-")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("true cost of the samples" if key == "true_cost" else "optimised cost of the samples")
    values = [r[key] for r in history]
    ax[0].set_yscale("log" if values and min(values) > 0 else "symlog")
    ax[1].plot(it, [r["success_train"] for r in history], "o-")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("success of the training samples")
    ax[1].set_ylim(-0.05, 1.05)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
