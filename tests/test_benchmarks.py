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
