"""One Meta-World episode against cleangate (runs in the metaworld venv: metaworld 3.1.1, mujoco 3.3.0).

- task: a Meta-World v3 env name (`drawer-open-v3`); initial state i = `metaworld.MT1(task, seed=0)
  .train_tasks[i]` (50 object/goal configurations, deterministic, the same in every process);
- views: a third-person camera (default `corner`, rotated 180° since Meta-World's corner cameras render
  upside down) and the gripper camera `gripperPOV`, rendered with `mujoco.Renderer` at 224 px;
- proprio (8, OFT-shaped): hand xyz (3), zeros for the rotation Meta-World has no control over (3), the
  gripper opening twice (2), i.e. `obs[0:3], 0,0,0, obs[3], obs[3]`;
- instruction: one written sentence per task (INSTRUCTIONS);
- actions: all of each chunk open loop; a 4-D chunk is used as (dx, dy, dz, grip); a wider one (OFT's 7)
  as (a0, a1, a2, -sign(2*a6-1)), i.e. translation + the OFT gripper rule; clipped to [-1, 1];
- success: the first step with `info["success"]` (Meta-World's own AutoTerminateOnSuccess rule), within
  `max_steps` (default 500 = the env's max_path_length).

Rendering: `render="query"` renders only when the policy is queried, `"every"` after every step (what a
recorder would do). `fast=True`: shadows, reflections and MSAA off.
"""

import time

import numpy as np

from common import oft_gripper, rotate_180

INSTRUCTIONS = {
    "assembly-v3": "pick up the ring and put it on the peg",
    "basketball-v3": "put the ball into the hoop",
    "bin-picking-v3": "move the puck from one bin to the other",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pick the ring off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet handle to close it",
    "faucet-open-v3": "turn the faucet handle to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "put the hand into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate back into the cabinet from the side",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate out of the cabinet from the side",
    "plate-slide-v3": "slide the plate out of the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal behind the wall",
    "reach-v3": "reach the goal",
    "reach-wall-v3": "reach the goal behind the wall",
    "shelf-place-v3": "place the puck on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "use the stick to pull the container",
    "stick-push-v3": "use the stick to push the container",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "close the window",
    "window-open-v3": "open the window",
}
#: The 10-task suite of reference/closed_loop_sims.md §1.5 (expert success >= 19/20 on each).
DEFAULT_SUITE = [
    "drawer-open-v3", "drawer-close-v3", "window-open-v3", "window-close-v3", "faucet-open-v3",
    "faucet-close-v3", "button-press-topdown-v3", "door-open-v3", "pick-place-v3", "push-v3",
]
IMAGE_SIZE = 224
INIT_STATES_PER_TASK = 50


def proprio_of(obs: np.ndarray) -> np.ndarray:
    g = float(obs[3])
    return np.array([obs[0], obs[1], obs[2], 0.0, 0.0, 0.0, g, g], dtype=np.float32)


def to_env_action(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32).reshape(-1)
    if a.size == 4:
        out = a.copy()
    elif a.size >= 7:
        out = np.array([a[0], a[1], a[2], oft_gripper(float(a[6]))], dtype=np.float32)
    else:
        out = np.zeros(4, np.float32)
        out[: min(3, a.size)] = a[: min(3, a.size)]
    return np.clip(out, -1.0, 1.0)


class MetaWorldEpisode:
    def __init__(self, task: str, init_state: int, fast: bool, render: str, cameras=("corner", "gripperPOV"),
                 max_steps: int = 0):
        import metaworld
        import mujoco

        t0 = time.perf_counter()
        if task not in INSTRUCTIONS:
            raise ValueError(f"unknown Meta-World task {task!r}")
        if not 0 <= init_state < INIT_STATES_PER_TASK:
            raise ValueError(f"initial state {init_state} out of 0..{INIT_STATES_PER_TASK - 1}")
        self._mujoco = mujoco
        self.task = task
        self.instruction = INSTRUCTIONS[task]
        mt1 = metaworld.MT1(task, seed=0)
        self.env = mt1.train_classes[task]()
        self.env.set_task(mt1.train_tasks[init_state])
        self.obs, _ = self.env.reset()
        self.max_steps = min(max_steps or self.env.max_path_length, self.env.max_path_length)
        self.render = render
        self.cameras = list(cameras)
        model = self.env.model
        if fast:
            model.vis.quality.offsamples = 0
        self.fast = fast
        self.renderer = mujoco.Renderer(model, IMAGE_SIZE, IMAGE_SIZE)
        self.setup_s = time.perf_counter() - t0

    def views(self) -> list:
        out = []
        flags = self._mujoco.mjtRndFlag
        for cam in self.cameras:
            self.renderer.update_scene(self.env.data, camera=cam)
            if self.fast:
                self.renderer.scene.flags[flags.mjRND_SHADOW] = 0
                self.renderer.scene.flags[flags.mjRND_REFLECTION] = 0
            img = self.renderer.render()
            out.append(rotate_180(img) if cam.startswith("corner") else np.ascontiguousarray(img))
        return out

    def run(self, policy) -> dict:
        steps, success, sim_s = 0, False, 0.0
        ended = "max_steps"
        t_start = time.perf_counter()
        while steps < self.max_steps and not success:
            t = time.perf_counter()
            views = self.views()
            sim_s += time.perf_counter() - t
            chunk = policy(views, proprio_of(self.obs), self.instruction)
            if chunk is None:
                ended = "serve_error"
                break
            for a in chunk:
                if steps >= self.max_steps:
                    break
                t = time.perf_counter()
                self.obs, _, _, truncated, info = self.env.step(to_env_action(a))
                if self.render == "every":
                    self.views()
                sim_s += time.perf_counter() - t
                steps += 1
                if info.get("success", 0.0) >= 1.0:
                    success, ended = True, "success"
                    break
                if truncated:
                    break
        return {
            "success": success,
            "steps": steps,
            "max_steps": self.max_steps,
            "ended": ended,
            "instruction": self.instruction,
            "cameras": self.cameras,
            "sim_s": round(sim_s, 3),
            "episode_s": round(time.perf_counter() - t_start, 3),
            "setup_s": round(self.setup_s, 3),
            "sim_steps_per_s": round(steps / sim_s, 2) if sim_s > 0 else None,
        }

    def close(self):
        try:
            self.renderer.close()
        except Exception:
            pass
        try:
            self.env.close()
        except Exception:
            pass


def run_episode(spec: dict, policy) -> dict:
    cams = spec.get("cameras") or ["corner", "gripperPOV"]
    ep = MetaWorldEpisode(spec["task"], int(spec["init_state"]), bool(spec.get("fast")), spec.get("render", "query"),
                          cams, int(spec.get("max_steps") or 0))
    try:
        out = ep.run(policy)
        out["task_name"] = spec["task"]
        return out
    finally:
        ep.close()
