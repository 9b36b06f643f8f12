"""BVH export: the file's hierarchy and channels reproduce the motion by forward kinematics."""

import numpy as np
from helpers import gait

from scemos_jax import bvh
from scemos_jax.rotations import quat_to_matrix
from scemos_jax.skeleton import JOINT_NAMES, PARENTS, forward_kinematics


def test_bvh_round_trip_by_forward_kinematics(tmp_path):
    pos, q = gait(30, heading=1.1, start=(0.5, -0.3))
    out = bvh.write_bvh(tmp_path / "walk.bvh", q, pos[:, 0], fps=20)
    names, parents, _offsets, values, frame_time = bvh.read_bvh(out)
    order = [JOINT_NAMES.index(n) for n in names]
    assert sorted(order) == list(range(22)) and abs(frame_time - 0.05) < 1e-6 and values.shape == (30, 6 + 3 * 21)
    assert all((p < 0 and PARENTS[o] < 0) or PARENTS[o] == order[p] for o, p in zip(order, parents))
    got = bvh.bvh_positions(out)  # [T, J, 3] in file order
    ref, _ = forward_kinematics(quat_to_matrix(q), pos[:, 0])
    np.testing.assert_allclose(got, ref[:, order], atol=1e-5)
    np.testing.assert_allclose(got, pos[:, order], atol=1e-4)  # gait() builds its positions with the rest offsets
