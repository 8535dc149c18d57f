"""Episodes of the embedded world: roll a ``World`` with a driver and record every agent.

Above the simulator and the drivers (``inmp.world.expert`` imports ``inmp.world.sim``), so
neither imports the other back.
"""

from __future__ import annotations

import numpy as np

from inmp.world.expert import ExpertDriver
from inmp.world.sim import World, WorldConfig
from inmp.world.types import Episode


def run_episode(cfg: WorldConfig, seed: int, policy=None) -> Episode:
    """Roll a World with the expert (default) or ``policy(world) -> (acc, steer)`` until done,
    recording every agent at sim_hz (ego = agent 0). A class as policy (e.g. LaneKeepingPolicy)
    is instantiated with the world first, for policies that keep state."""
    world = World(cfg, seed)
    policy = ExpertDriver if policy is None else policy
    if isinstance(policy, type):
        policy = policy(world)
    frames, commands = [world.agents()], [world.command()]
    while not world.status()["done"]:
        world.step(*policy(world))
        frames.append(world.agents())
        commands.append(world.command())
    return to_episode(world, frames, commands)


def to_episode(world: World, frames: list[dict], commands: list[int]) -> Episode:
    """The ``Episode`` of recorded ``World.agents()`` frames and commands (ego = agent 0)."""
    ids = np.unique(np.concatenate([f["ids"] for f in frames]))
    col = {int(i): k for k, i in enumerate(ids)}
    S, A = len(frames), len(ids)
    states = np.zeros((S, A, 5), np.float32)
    valid = np.zeros((S, A), bool)
    cls = np.zeros(A, np.int64)
    size = np.zeros((A, 3), np.float32)
    color = np.zeros((A, 3), np.uint8)
    for s, f in enumerate(frames):
        cols = np.array([col[int(i)] for i in f["ids"]])
        states[s, cols] = f["states"]
        valid[s, cols] = True
        cls[cols], size[cols], color[cols] = f["cls"], f["size"], f["color"]
    st = world.status()
    info = {
        "scenario": world.cfg.scenario,
        "seed": world.seed,
        "success": st["goal"],
        "collision": st["collision"],
        "offroad": st["offroad"],
        "goal": st["goal"],
        "timeout": st["timeout"],
        "unsafe": st["unsafe"],
        "steps": S - 1,
    }
    return Episode(
        dt=world.dt,
        states=states,
        valid=valid,
        cls=cls,
        size=size,
        color=color,
        route=world.planner_route.astype(np.float32),
        command=np.array(commands, np.int64),
        road=world.road,
        info=info,
    )
