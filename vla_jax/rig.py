"""The rig's constants, defined once: what every recording, batch, model and rollout agrees on.

Raw state and raw action: 23 values `[pos(3), quat(4) (w, x, y, z), hand_joints(16)]`, metres and
radians in the robot base (world) frame. Cameras, in the order of every camera axis N. The
collaborator's hand: 21 keypoints in MediaPipe order. Target cubes: 0 red, 1 blue.
"""

RAW_DIM = 23
POSITION = slice(0, 3)
QUATERNION = slice(3, 7)
JOINTS = slice(7, 23)
NUM_HAND_JOINTS = 16

CAMERAS = ("hand_left", "hand_right", "front", "top")
NUM_KEYPOINTS = 21
NUM_TARGETS = 2
