"""The rig's constants agree with each other and with the simulated rig that uses them."""

import numpy as np

from vla_jax import rig


def test_raw_layout_partitions_the_23_values():
    covered = np.concatenate([np.arange(rig.RAW_DIM)[part] for part in (rig.POSITION, rig.QUATERNION, rig.JOINTS)])
    np.testing.assert_array_equal(covered, np.arange(rig.RAW_DIM))
    assert (len(range(rig.RAW_DIM)[rig.POSITION]), len(range(rig.RAW_DIM)[rig.QUATERNION])) == (3, 4)
    assert len(range(rig.RAW_DIM)[rig.JOINTS]) == rig.NUM_HAND_JOINTS == 16


def test_the_simulated_rig_has_every_camera_and_keypoint():
    import mujoco

    from vla_jax.sim import collaborator, scene

    model = scene.build_model("A")
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    assert sorted(names) == sorted(rig.CAMERAS) and len(set(rig.CAMERAS)) == 4
    # MediaPipe's hand: a wrist and four joints per digit, joined by 20 bones
    assert sorted({k for bone in collaborator.BONES for k in bone}) == list(range(rig.NUM_KEYPOINTS))
    assert len(collaborator.BONES) == rig.NUM_KEYPOINTS - 1 == 20
