"""Simulator steps per second with rendering, without a server (a constant 8-step chunk stands in for the
policy), for each rendering setting: default vs fast (shadows, reflections, MSAA off), rendering every step
vs only the steps the policy reads. Run it in the simulator's venv:

    MUJOCO_GL=egl $VENVS/libero/bin/python benches/closed_loop/sim_speed.py --sim libero --steps 80
    MUJOCO_GL=egl $VENVS/metaworld/bin/python benches/closed_loop/sim_speed.py --sim metaworld --steps 200

Steps/s = env steps (LIBERO: including the 10 wait steps) / time in env.step + rendering + preprocessing
(the harness's `sim_s`); env creation and reset are reported separately (setup_s).
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def constant_policy(dim):
    chunk = np.zeros((8, dim), np.float32)
    chunk[:, 0] = 0.2  # move a little so the scene changes
    if dim >= 7:
        chunk[:, 6] = 0.0  # open

    def policy(views, proprio, instruction):
        assert all(v.shape == (224, 224, 3) for v in views)
        return chunk

    return policy


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", choices=["libero", "metaworld"], required=True)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--settings", default="default/every,fast/every,fast/query")
    a = ap.parse_args()
    rows = []
    for setting in a.settings.split(","):
        quality, render = setting.split("/")
        fast = quality == "fast"
        if a.sim == "libero":
            import sim_libero

            ep = sim_libero.LiberoEpisode("libero_spatial", 0, 0, fast, render, hard_reset=False, max_steps=a.steps)
            out = ep.run(constant_policy(7))
        else:
            import sim_metaworld

            ep = sim_metaworld.MetaWorldEpisode("drawer-open-v3", 0, fast, render, max_steps=a.steps)
            out = ep.run(constant_policy(4))
        ep.close()
        rows.append({"sim": a.sim, "setting": setting, "steps": out["steps"] + out.get("wait_steps", 0),
                     "sim_s": out["sim_s"], "steps_per_s": out["sim_steps_per_s"], "setup_s": out["setup_s"]})
        print(json.dumps(rows[-1]), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
