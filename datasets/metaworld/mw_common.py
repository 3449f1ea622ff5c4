"""What the MetaWorld collector and evaluation client share: the tasks and their
instructions, environment construction, the camera image (upright), the state vector, and the
action repeat. Keeping one definition here is what makes training and evaluation see the same
observations.

Camera: MetaWorld's `corner` camera is defined rolled by 180 degrees (`xyaxes="-1 1 0 -0.2
-0.2 -1"` in xyz_base.xml: its image "up" axis points down), so its frames come out upside
down; they are rotated by 180 degrees here (gymnasium's renderer already flips OpenGL's
bottom-up rows, so a vertical flip alone would mirror the scene).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import numpy as np  # noqa: E402

# The five benchmark tasks (MetaWorld's easy and medium groups) and their instructions.
TASKS = {
    "reach-v3": "reach the red goal",
    "button-press-topdown-v3": "press the button down from above",
    "drawer-close-v3": "close the drawer",
    "door-open-v3": "open the door",
    "pick-place-v3": "pick up the puck and place it at the goal",
}

# Cameras defined upside down in MetaWorld's scene (see the module docstring).
ROLLED_CAMERAS = {"corner"}

STATE_NAMES = ["hand.x", "hand.y", "hand.z", "gripper.opening"]
ACTION_NAMES = ["delta.x", "delta.y", "delta.z", "grip.effort"]


def make_env(task: str, seed: int, size: int, camera: str):
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* environments)

    if task not in TASKS:
        raise SystemExit(f"unknown MetaWorld task '{task}': expected one of {', '.join(TASKS)}")
    return gym.make(
        "Meta-World/MT1",
        env_name=task,
        seed=seed,
        render_mode="rgb_array",
        camera_name=camera,
        width=size,
        height=size,
    )


def expert(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def image(env, camera: str) -> np.ndarray:
    """The rendered RGB frame, upright, uint8 [H, W, 3]."""
    frame = env.render()
    if camera in ROLLED_CAMERAS:
        frame = frame[::-1, ::-1]
    return np.ascontiguousarray(frame, dtype=np.uint8)


def state(obs: np.ndarray) -> np.ndarray:
    """Proprioception only: hand position (m) and gripper opening. Object and goal positions
    stay out: the policy has to see them."""
    return np.asarray(obs[:4], dtype=np.float32)


def step(env, action: np.ndarray, repeat: int):
    """Apply one policy action for `repeat` simulator steps; success if any step succeeded."""
    success = False
    done = False
    obs = None
    for _ in range(repeat):
        obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
        success = success or bool(info.get("success", 0.0))
        done = terminated or truncated
        if success or done:
            break
    return obs, success, done


def wilson(successes: int, n: int, z: float = 1.96) -> list[float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return [0.0, 1.0]
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [max(0.0, c - h), min(1.0, c + h)]
