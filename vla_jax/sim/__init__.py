"""The simulated rig: Panda-kinematics arm with a 16-joint hand, two cubes, four cameras and a
mocap human collaborator, on MuJoCo's C engine or MJX (docs/SIM.md has the full description).

Public API (all batched over a leading world axis W):

    env = env.make_env(task, collaborator, engine="mujoco" | "mjx", control_hz=10)
    state = env.reset(keys[W], target=None)        # State: obs, success, failure, done, metrics
    state = env.step(state, actions[W, 23])        # [pos3, quat4 wxyz, hand16], world frame
    teleop = teleop.Teleop(env); params = teleop.init(keys, state); actions = teleop(params, state)
    images = render.render_states(env, state, render.SceneRenderer(env.model, 128, 128))  # [W, 4, H, W, 3]
    tasks.TASKS, tasks.FAILURES, collaborator.IDENTITIES (the cameras: vla_jax.rig.CAMERAS)
    python -m vla_jax.sim.generate --task pick --episodes N --collaborator A --out DIR [--workers 2]
"""
