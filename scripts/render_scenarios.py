"""Render one picture of each scenario (the README's) into docs/images/.

    .venv/bin/python scripts/render_scenarios.py
"""

from pathlib import Path

import gymnasium as gym
from PIL import Image

import kdp_lerobot  # noqa: F401
from kdp_lerobot.expert import RuleExpert

OUT = Path(__file__).resolve().parent.parent / "docs" / "images"

if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    for name, steps in [("InRamp", 95), ("Intersection", 75), ("Roundabout", 95)]:
        env = gym.make(f"kdp_lerobot/{name}-v0", render_mode="rgb_array")
        env.reset(seed=4)
        expert = RuleExpert()
        for _ in range(steps):  # drive the expert into the interesting part
            _, _, term, trunc, _ = env.step(expert.act(env))
            if term or trunc:
                break
        Image.fromarray(env.render()).save(OUT / f"{name.lower()}.png", optimize=True)
        print("wrote", OUT / f"{name.lower()}.png")
