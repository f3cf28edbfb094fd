"""The benchmarks' task variants (benchmarks.env_throughput.make_task)."""

import mujoco
import pytest

from benchmarks import env_throughput as et


def test_dense_variant_switches_only_the_jacobian():
    base, dense = et.make_task("cheetah_jump"), et.make_task("cheetah_jump@dense")
    assert dense.name == "cheetah_jump@dense"
    assert base.mj_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert dense.mj_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    assert dense.xml.replace('jacobian="dense"', 'jacobian="sparse"') == base.xml
    assert dense.mj_model.nv == base.mj_model.nv and dense.T == base.T


def test_unknown_variant_is_named():
    with pytest.raises(ValueError, match="NAME@dense"):
        et.make_task("cheetah_jump@bogus")


def test_gpu_script_gives_functions_every_option_of_its_command_line():
    # the GPU script calls benchmarks.functions.run_case directly; an option added to that script's
    # command line must reach it too (a missing attribute once failed the GPU run's functions section)
    from benchmarks import functions as fb
    from benchmarks import gpu

    args = gpu.functions_args(dict(gpu.SMOKE))
    defaults = fb.build_parser().parse_args([])
    assert set(vars(args)) == set(vars(defaults))
    assert args.no_numpy and args.sample_backend == "native"
    assert args.em_early_stop is None and args.em_standardize is False
