"""Many seeds of one MDGPS or S3G run in one compiled program, sharded over devices.

    keys = jax.random.split(jax.random.PRNGKey(0), 8)              # S = 8 seeds
    state = parallel.init_seeds(algo, keys)                          # every leaf [S, ...]
    mesh = parallel.make_mesh(num_seeds=8)                           # axes ("seed", "mdp")
    state = parallel.shard_state(state, mesh)
    step = parallel.sharded_iteration(algo, mesh, state)
    for _ in range(iterations):
        state, metrics = step(state)                                 # metrics: every leaf [S, ...]

``algo`` is an ``mdgps.MDGPS`` or an ``s3g.S3G``. Its training state is one pytree
(``MDGPSState`` / ``S3GState``), so S seeds of a run are that pytree with a leading axis S
and one iteration of all of them is ``jax.vmap(algo._iteration)``: the seeds differ in their
PRNG key (sampling noise, EM initialisation, minibatches); the settings, the MDPs, the
initial network weights (``config.policy_seed``) and the initial learned reward
(``ioc_config.seed``) are the algorithm's and shared.

Devices. ``make_mesh`` arranges the devices as a 2-D ``jax.sharding.Mesh`` with axes
``("seed", "mdp")``. ``state_shardings`` places every leaf's seed axis (axis 0) over
``"seed"`` and, where a leaf has a per-condition axis (axis 1: the controllers, step
multipliers, dynamics priors and previous models of the MDPs; for S3G also the sample
archive, whose axis is iterations x MDPs x samples), that axis over ``"mdp"`` when its
length divides evenly; everything else (the network, its optimiser state, the learned reward,
the proposal archive) is replicated over ``"mdp"``. ``sharded_iteration`` is
``jax.jit(jax.vmap(algo._iteration))`` with these shardings as ``in_shardings`` and
``out_shardings``: XLA's partitioner (GSPMD) splits the program, the seeds need no
communication (but for the stopping tests of loops that run until the slowest seed is done,
such as the C-step's dual search), the per-condition work is split where the partitioner can
follow the condition axis, and the state stays on the devices between iterations. On one device it
is exactly the vmapped run; the values are those of the unsharded run up to float32
rounding (reductions may be summed in another order).

Several hosts. Call ``maybe_initialize_distributed()`` at the very start of every process
(before any other JAX call). It runs ``jax.distributed.initialize`` when the variables
``JAX_COORDINATOR_ADDRESS`` (the one ``jax.distributed`` itself reads), ``JAX_NUM_PROCESSES``
and ``JAX_PROCESS_ID`` are set (or, with ``auto=True``, with JAX's cluster auto-detection:
SLURM, Open MPI, ...), and does nothing in a single process. Afterwards ``jax.devices()``
lists the devices of every process, ``make_mesh`` spans them all, and every process runs the
same program on the same (identically built) state; ``shard_state`` then keeps on each
process only the shards of its own devices. Values spanning other processes' devices are
read with ``jax.experimental.multihost_utils.process_allgather``.

The native physics backend steps MuJoCo on the host through ``jax.pure_callback``; it works
with ``seeds_iteration`` (vmap on one device) but cannot be sharded: the sharded functions
raise ``ValueError`` naming the config field ``backend``.
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from s3g_jax.algo import mdgps
from s3g_jax.algo import s3g as s3g_lib

Array = jax.Array
AXES = ("seed", "mdp")

# MDGPSState fields whose leaves carry a per-condition axis M right after the seed axis.
_MDP_FIELDS = ("traj", "eta", "step_mult", "dyn_prior", "prev")
# S3GState fields whose leaves carry a condition-derived axis (iterations x M x N) after the seed axis.
_S3G_MDP_FIELDS = ("samples",)


# ---------------------------------------------------------------------- several processes
def maybe_initialize_distributed(auto: bool = False) -> bool:
    """Join a multi-process JAX job if this process is part of one; no-op otherwise.

    Reads ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0), ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID``; when all three are set and there is more than one process, calls
    ``jax.distributed.initialize(coordinator, num_processes, process_id)``. With ``auto=True``
    and the variables unset, calls ``jax.distributed.initialize()`` and lets JAX detect the
    cluster (SLURM, Open MPI, Kubernetes, Cloud TPU). Must run before any other JAX call.
    Returns whether the process is (now) part of a distributed job.
    """
    if jax.distributed.is_initialized():
        return True
    addr = os.environ.get("JAX_COORDINATOR_ADDRESS")
    num = os.environ.get("JAX_NUM_PROCESSES")
    pid = os.environ.get("JAX_PROCESS_ID")
    if addr and num is not None and pid is not None:
        if int(num) <= 1:
            return False
        jax.distributed.initialize(coordinator_address=addr, num_processes=int(num), process_id=int(pid))
        return True
    if auto:
        jax.distributed.initialize()
        return True
    return False


# ---------------------------------------------------------------------- helpers
def policy_algo(algo) -> mdgps.MDGPS:
    """The MDGPS inside ``algo`` (itself, or the policy update of an S3G)."""
    return algo.algo if isinstance(algo, s3g_lib.S3G) else algo


def check_shardable(algo) -> None:
    """Raise ``ValueError`` if ``algo``'s physics cannot run inside a sharded program."""
    backend = policy_algo(algo).config.backend
    if backend != "mjx":
        raise ValueError(
            f"config field 'backend': sharding over devices needs backend='mjx'; the {backend!r} backend steps "
            f"the physics on the host through jax.pure_callback, which cannot be partitioned (got {backend!r}). "
            "Fix: set backend='mjx' in the MDGPS config (dataclasses.replace(config, backend='mjx'), or "
            "--set backend=mjx on the command line), or batch the seeds on one device with seeds_iteration.")


def num_seeds(state) -> int:
    """S, the length of the leading seed axis of a seed-batched state."""
    return int(jax.tree_util.tree_leaves(state)[0].shape[0])


def select_seed(tree, i: int):
    """Seed ``i`` of a seed-batched pytree (every leaf [S, ...] -> [...])."""
    return jax.tree.map(lambda a: a[i], tree)


def stack_seeds(trees: Sequence[Any]):
    """Stack S pytrees of one structure along a new leading seed axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


# ---------------------------------------------------------------------- seed-batched state
def init_seeds(algo, keys: Array, vectorize: bool = True):
    """Fresh training states of S seeds, every leaf with a leading axis S.

    Args:
      algo: ``mdgps.MDGPS`` or ``s3g.S3G``.
      keys: PRNG keys [S, 2] (e.g. ``jax.random.split(key, S)``); seed i's state is
        ``algo.init(keys[i])``.
      vectorize: build all seeds with one compiled ``jax.vmap(algo.init)``; if ``algo.init`` is not
        traceable (a ``policy_init`` with Python control flow on values, ...) or with
        ``vectorize=False``, the S states are built one by one and stacked.

    Returns the state, committed to the default device (``shard_state`` moves it).
    """
    keys = jnp.asarray(keys)
    if keys.ndim != 2:
        raise ValueError(f"keys must be [S, 2] PRNG keys (jax.random.split(key, S)), got shape {keys.shape}")
    state = None
    if vectorize:
        try:
            state = jax.jit(jax.vmap(algo.init))(keys)
        except TypeError:  # jax.errors.ConcretizationTypeError and the tracer conversion errors
            state = None
    if state is None:
        state = stack_seeds([algo.init(k) for k in keys])
    return mdgps.commit(state)


def seeds_iteration(algo) -> Callable:
    """``jax.jit(jax.vmap(algo._iteration))``: one iteration of every seed.

    ``state`` [S, ...] -> (state [S, ...], metrics, every leaf [S, ...]). The program runs where
    its input lies (one device); any backend. Under vmap the iteration counter is batched; the
    iteration's first-iteration choices are ``where`` selects, not ``lax.cond``, so no branch runs twice.
    """
    return jax.jit(jax.vmap(algo._iteration))


# ---------------------------------------------------------------------- mesh and placements
def make_mesh(num_seed_shards: Optional[int] = None, num_seeds: Optional[int] = None,
              devices: Optional[Sequence[Any]] = None) -> Mesh:
    """A ``Mesh`` of ``devices`` (default ``jax.devices()``: all devices of all processes) with
    axes ``("seed", "mdp")`` of sizes (num_seed_shards, D / num_seed_shards).

    num_seed_shards: size of the seed axis; must divide the number of devices D. Default: with
      ``num_seeds`` given, the largest divisor of D that also divides num_seeds (gcd), so each
      device holds whole seeds and the remaining factor splits the MDPs (8 seeds on 2 devices:
      (2, 1); 2 seeds on 4 devices: (2, 2)); without it, D (every device on the seed axis).
    """
    devices = list(jax.devices() if devices is None else devices)
    D = len(devices)
    if num_seed_shards is None:
        num_seed_shards = math.gcd(D, num_seeds) if num_seeds else D
    if num_seed_shards < 1 or D % num_seed_shards:
        raise ValueError(f"num_seed_shards={num_seed_shards} must divide the number of devices ({D})")
    grid = np.array(devices, dtype=object).reshape(num_seed_shards, D // num_seed_shards)
    return Mesh(grid, AXES)


def _mdp_flags(state) -> Any:
    """A pytree of bools like ``state``: whether the leaf's axis 1 is a condition axis."""
    def fields(st, names):
        return type(st)(**{f: jax.tree.map(lambda _: f in names, getattr(st, f)) for f in st._fields})

    if isinstance(state, s3g_lib.S3GState):
        out = fields(state, _S3G_MDP_FIELDS)
        return out._replace(policy=fields(state.policy, _MDP_FIELDS))
    if isinstance(state, mdgps.MDGPSState):
        return fields(state, _MDP_FIELDS)
    return jax.tree.map(lambda _: False, state)


def partition_specs(state, mesh: Mesh, shard_mdps: bool = True):
    """``PartitionSpec`` of every leaf of a seed-batched state (leaves may be arrays or
    ``jax.ShapeDtypeStruct``): ``P("seed")``, or ``P("seed", "mdp")`` for condition axes whose
    length the ``"mdp"`` axis divides (with ``shard_mdps``)."""
    S = num_seeds(state)
    n_seed, n_mdp = mesh.shape["seed"], mesh.shape["mdp"]
    if S % n_seed:
        raise ValueError(f"{S} seeds cannot be split over the mesh's seed axis of size {n_seed}: "
                         f"use a number of seeds divisible by it, or make_mesh(num_seeds={S})")

    def spec(leaf, flag):
        if leaf.shape[:1] != (S,):
            raise ValueError(f"every leaf needs the leading seed axis of length {S}; got shape {leaf.shape}")
        if shard_mdps and n_mdp > 1 and flag and len(leaf.shape) >= 2 and leaf.shape[1] % n_mdp == 0:
            return P("seed", "mdp")
        return P("seed")

    return jax.tree.map(spec, state, _mdp_flags(state))


def state_shardings(state, mesh: Mesh, shard_mdps: bool = True):
    """``NamedSharding`` of every leaf (see ``partition_specs``)."""
    return jax.tree.map(lambda p: NamedSharding(mesh, p), partition_specs(state, mesh, shard_mdps),
                        is_leaf=lambda x: isinstance(x, P))


def shard_state(state, mesh: Mesh, shard_mdps: bool = True):
    """``state`` (every leaf [S, ...]) placed on the mesh's devices by ``state_shardings``.

    With several processes every process passes the same state (built the same way); it is
    copied to the host first and each process keeps the shards of its own devices."""
    shardings = state_shardings(state, mesh, shard_mdps)
    if jax.process_count() > 1:
        state = jax.device_get(state)
    return jax.device_put(state, shardings)


def sharded_iteration(algo, mesh: Mesh, state, shard_mdps: bool = True, donate: bool = False) -> Callable:
    """One iteration of every seed as one program partitioned over ``mesh``.

    Args:
      algo: ``mdgps.MDGPS`` or ``s3g.S3G`` with ``backend="mjx"``.
      mesh: from ``make_mesh``.
      state: a seed-batched state (or its ``jax.eval_shape``): fixes the placements.
      shard_mdps: split the condition axes over ``"mdp"`` too (else replicate them there).
      donate: donate the input state's buffers to the output (halves the state's memory; the
        input state cannot be used afterwards).

    Returns ``step(state) -> (state, metrics)``: the state with ``state_shardings``, the
    metrics (every leaf [S, ...]) with their seed axis over ``"seed"``.
    """
    check_shardable(algo)
    shardings = state_shardings(state, mesh, shard_mdps)
    metrics_sharding = NamedSharding(mesh, P("seed"))
    return jax.jit(jax.vmap(algo._iteration), in_shardings=(shardings,),
                   out_shardings=(shardings, metrics_sharding), donate_argnums=(0,) if donate else ())


def device_count(tree) -> int:
    """Number of distinct devices the leaves of ``tree`` live on."""
    return len(set().union(*(leaf.sharding.device_set for leaf in jax.tree_util.tree_leaves(tree))))


# ---------------------------------------------------------------------- a whole run
def run(algo, keys: Array, iterations: int, mesh: Any = None, shard_mdps: bool = True,
        callback: Optional[Callable[[int, Any], None]] = None) -> Tuple[Any, List[Any]]:
    """``iterations`` iterations of S seeds (``keys`` [S, 2]).

    With ``mesh`` (or ``mesh="auto"``: ``make_mesh(num_seeds=S)``) the program is sharded over its
    devices, else it is the vmapped run on the default device. Returns the final state and the
    list of per-iteration metrics (device arrays, every leaf [S, ...]); ``callback(i, metrics)``
    is called after each iteration.
    """
    if mesh is not None:
        check_shardable(algo)
    state = init_seeds(algo, keys)
    if mesh is None:
        step = seeds_iteration(algo)
    else:
        if isinstance(mesh, str) and mesh == "auto":
            mesh = make_mesh(num_seeds=num_seeds(state))
        state = shard_state(state, mesh, shard_mdps)
        step = sharded_iteration(algo, mesh, state, shard_mdps)
    history = []
    for i in range(iterations):
        state, metrics = step(state)
        history.append(metrics)
        if callback is not None:
            callback(i, metrics)
    return state, history
