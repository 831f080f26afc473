"""2D pymunk toy task for FlowDPG: key -> gate -> goal, with an analytical chunk value.

A point-mass agent (radius 0.03) lives in the box [-1, 1]^2. A static block sits in the middle
(|x| < 0.4, |y| < 0.15), so the way up goes around it on the left or on the right: the scripted
demonstrations are bimodal. Three sequential stages (so SARM has something to learn):

    stage 1  key   : touch the key (it then rides with the agent)
    stage 2  gate  : carry the key past the block (y > GATE_Y after stage 1)
    stage 3  goal  : reach the goal disc (centre (0, 0.85), radius 0.2, against the top wall) with
                     stages 1-2 done  -> success, terminated

Time limit MAX_STEPS; reaching it without success ends the episode too (``truncated`` is True; time
is in the observation, so the trainer treats it as terminal).

Gymnasium API: ``ToyEnv`` is a ``gymnasium.Env``; importing this module registers it as
``flowdpg/Toy-v0``, so ``gymnasium.make("flowdpg/Toy-v0")`` works (no TimeLimit wrapper: the env
truncates at max_steps itself). reset(seed=, options=) seeds Gymnasium's ``self.np_random`` (the
same stream as ``np.random.default_rng(seed)``; an unseeded reset continues that stream) and returns
(obs, info); step(a) returns (obs, reward float, terminated, truncated, info). ``render()`` returns
a top view, uint8 (RENDER_SIZE, RENDER_SIZE, 3), drawn by a small numpy rasteriser (goal disc,
block, key, agent); "rgb_array" is the only render mode, and render() returns the frame for
render_mode=None too.

Spaces (gymnasium.spaces.Box):
    action  a in [-1, 1]^2: commanded velocity / V_MAX. Each control step of DT seconds sets the
            body velocity to V_MAX * clip(a) and advances pymunk by SUBSTEPS substeps.
    obs     o = [agent_x, agent_y, key_x, key_y, t / MAX_STEPS]  (5,). The privileged stage is not
            in it, but it is inferable: a held key sits on the agent.

Analytical value (for the gradient checks, ``analytic_q``). In free motion (no contact) the dynamics
are linear: p_{k+1} = p_k + STEP * a_k with STEP = V_MAX * DT, so the position after an H-step chunk
is p_H = p_0 + STEP * sum_k a_k in closed form (``chunk_end_position``). The chunk value is defined
as Q_an(o, a) = -min_j ||p_H - w_j||^2 over the current stage's way-points w_j: the key (one mode),
the two gate way-points left/right of the block (two modes: the multimodal setting), the goal (one
mode). Its gradient is closed-form: dQ/da_k = -2 STEP (p_H - w_j*). ``tests/test_toy_env.py`` checks
that pymunk agrees with the closed form in free motion, and that it does not claim to where the
block is hit.
"""
from dataclasses import dataclass

import gymnasium
import numpy as np
import pymunk
import torch
from gymnasium.spaces import Box

ARENA = 1.0
AGENT_RADIUS = 0.03
BLOCK_HALF = (0.4, 0.15)          # static block, centred at the origin
KEY_RADIUS = 0.12                 # touch distance (agent centre to key centre)
GATE_Y = 0.2                      # carrying the key above this line completes the gate stage
GATE_WAYPOINTS = ((-0.7, 0.3), (0.7, 0.3))
GOAL = (0.0, 0.85)
GOAL_RADIUS = 0.2
DT = 0.05                         # control period, seconds
SUBSTEPS = 2
V_MAX = 1.0                       # units / s at |a| = 1
STEP = V_MAX * DT                 # displacement per control step at |a| = 1 (closed form uses it)
MAX_STEPS = 80
STAGE_NAMES = ("key", "gate", "goal")
OBS_DIM, ACT_DIM = 5, 2
COLLISION_AGENT, COLLISION_KEY = 1, 2
RENDER_SIZE = 200                 # render() frame, pixels per side (100 pixels per world unit)
RENDER_COLOURS = {"background": (245, 245, 240), "goal": (150, 215, 150), "block": (90, 90, 100),
                  "key": (235, 175, 30), "agent": (40, 90, 210)}
ENV_ID = "flowdpg/Toy-v0"


@dataclass
class DemoConfig:
    """Scripted demonstrator. Suboptimality: a per-episode speed factor below 1 and action noise."""
    speed_low: float = 0.4        # per-episode speed factor c ~ U[speed_low, speed_high]
    speed_high: float = 1.0
    noise_std: float = 0.3        # Gaussian noise added to each action (before clipping)
    waypoint_tol: float = 0.06


def privileged_progress(agent, key, stages):
    """phi in [0, 1]: 1 - (remaining way-point path length) / 3.  Used only to annotate SARM
    data."""
    agent, key = np.asarray(agent), np.asarray(key)
    goal = np.asarray(GOAL)
    gates = [np.asarray(g) for g in GATE_WAYPOINTS]
    if stages[1]:
        rem = np.linalg.norm(agent - goal)
    elif stages[0]:
        rem = min(np.linalg.norm(agent - g) + np.linalg.norm(g - goal) for g in gates)
    else:
        rem = np.linalg.norm(agent - key) + min(np.linalg.norm(key - g) + np.linalg.norm(g - goal)
                                                for g in gates)
    if stages[2]:
        rem = 0.0
    return float(np.clip(1.0 - rem / 3.0, 0.0, 1.0))


class ToyEnv(gymnasium.Env):
    """Gymnasium env: reset(seed=, options=) -> (obs, info);
    step(a) -> (obs, r, terminated, truncated, info).

    The env's own reward is an oracle version of Eq. (chunkreward) per step (privileged progress
    difference + 1 per stage advance + 5 on success / -1 on timeout); training uses SARM instead.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / DT)}

    def __init__(self, max_steps=MAX_STEPS, render_mode=None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.max_steps, self.render_mode = max_steps, render_mode
        self.observation_space = Box(np.array([-1, -1, -1, -1, 0], np.float32),
                                     np.array([1, 1, 1, 1, 1], np.float32))
        self.action_space = Box(-np.ones(2, np.float32), np.ones(2, np.float32))
        self.space = None

    # ---------------------------------------------------------------- world
    def _build(self, start, key):
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0                   # no damping: free motion is exactly p += v dt
        static = space.static_body
        a, bx, by = ARENA, *BLOCK_HALF
        walls = [((-a, -a), (a, -a)), ((a, -a), (a, a)), ((a, a), (-a, a)), ((-a, a), (-a, -a))]
        for p, q in walls:
            space.add(pymunk.Segment(static, p, q, 0.0))
        space.add(pymunk.Poly(static, [(-bx, -by), (bx, -by), (bx, by), (-bx, by)]))
        body = pymunk.Body(1.0, float("inf"))   # point mass: no rotation
        body.position = tuple(start)
        shape = pymunk.Circle(body, AGENT_RADIUS)
        shape.collision_type = COLLISION_AGENT
        space.add(body, shape)
        key_shape = pymunk.Circle(static, KEY_RADIUS - AGENT_RADIUS, offset=tuple(key))
        key_shape.sensor = True
        key_shape.collision_type = COLLISION_KEY
        space.add(key_shape)
        space.on_collision(COLLISION_AGENT, COLLISION_KEY, begin=self._on_key)
        self.space, self.body, self.agent_shape = space, body, shape

    def _on_key(self, arbiter, space, data):
        self._key_touched = True

    # ---------------------------------------------------------------- API
    def reset(self, seed=None, options=None):
        super().reset(seed=seed)  # Gymnasium seeding: self.np_random = default_rng(seed)'s stream
        rng = self.np_random
        start = np.array([rng.uniform(-0.3, 0.3), -0.85])
        self.key_home = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.55, -0.45)])
        self._build(start, self.key_home)
        self._key_touched = False
        self.stages = np.zeros(3, bool)
        self.t = 0
        self.collisions = 0
        return self._obs(), self._info()

    @property
    def agent(self):
        return np.array(self.body.position)

    @property
    def key(self):
        return self.agent if self.stages[0] else self.key_home

    def _obs(self):
        return np.array([*self.agent, *self.key, self.t / self.max_steps], np.float32)

    def _info(self):
        return {"stage": int(self.stages.sum()), "stage_flags": self.stages.copy(),
                "success": bool(self.stages[2]),
                "progress": privileged_progress(self.agent, self.key, self.stages),
                "collisions": self.collisions}

    def step(self, action):
        if self.space is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACT_DIM,):
            raise ValueError(f"toy action must have shape ({ACT_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"toy action contains NaN or Inf: {a.tolist()}")
        a = np.clip(a, -1.0, 1.0)                  # documented: out-of-range actions are clipped
        phi0, n0 = privileged_progress(self.agent, self.key, self.stages), self.stages.sum()
        h = DT / SUBSTEPS
        for _ in range(SUBSTEPS):
            vel, hit = self._slide(V_MAX * a)
            self.collisions += hit
            self.body.velocity = tuple(vel)
            self.space.step(h)
        self.t += 1
        self._update_stages()
        info = self._info()
        terminated = bool(self.stages[2])
        truncated = (not terminated) and self.t >= self.max_steps
        r = info["progress"] - phi0 + float(self.stages.sum() - n0)
        r += 5.0 if terminated else (-1.0 if truncated else 0.0)
        return self._obs(), float(r), terminated, truncated, info

    def render(self):
        """Top view, RGB uint8 (RENDER_SIZE, RENDER_SIZE, 3), row 0 at the top wall (y = +1): the
        goal disc, the block, the key (its touch disc, KEY_RADIUS - AGENT_RADIUS) and the agent,
        painted in that order."""
        if self.space is None:
            raise RuntimeError("call reset() before render()")
        # pixel centres, world units
        c = (np.arange(RENDER_SIZE) + 0.5) * (2 * ARENA / RENDER_SIZE) - ARENA
        x, y = c[None, :], -c[:, None]   # (1, W) column x, (H, 1) row y (y up, row 0 on top)
        img = np.empty((RENDER_SIZE, RENDER_SIZE, 3), np.uint8)
        img[:] = RENDER_COLOURS["background"]

        def disc(centre, radius):
            return (x - centre[0]) ** 2 + (y - centre[1]) ** 2 < radius ** 2

        img[disc(GOAL, GOAL_RADIUS)] = RENDER_COLOURS["goal"]
        img[(np.abs(x) < BLOCK_HALF[0]) & (np.abs(y) < BLOCK_HALF[1])] = RENDER_COLOURS["block"]
        img[disc(self.key, KEY_RADIUS - AGENT_RADIUS)] = RENDER_COLOURS["key"]
        img[disc(self.agent, AGENT_RADIUS)] = RENDER_COLOURS["agent"]
        return img

    def _slide(self, vel):
        """Velocity control with contacts: pymunk integrates positions with the velocity we set
        before it solves contacts, so the commanded velocity's component into each current contact
        is removed (the agent slides along walls instead of tunnelling).  In free motion vel is
        returned unchanged."""
        normals = []

        def visit(arb):
            if not any(sh.sensor for sh in arb.shapes):
                n = np.array(arb.contact_point_set.normal)
                normals.append(n if arb.shapes[0] is self.agent_shape else -n)
        self.body.each_arbiter(visit)
        for n in normals:
            vel = vel - max(0.0, float(vel @ n)) * n
        return vel, int(bool(normals))

    def _update_stages(self):
        p = self.agent
        if not self.stages[0] and (self._key_touched
                                   or np.linalg.norm(p - self.key_home) < KEY_RADIUS):
            self.stages[0] = True
        if self.stages[0] and not self.stages[1] and p[1] > GATE_Y:
            self.stages[1] = True
        if self.stages[1] and np.linalg.norm(p - np.asarray(GOAL)) < GOAL_RADIUS:
            self.stages[2] = True


# -------------------------------------------------------------------- scripted demonstrator
def demo_plan(obs, rng):
    """Way-points of one demonstration: key, then around the block on a random side, then the
    goal."""
    side = rng.choice([-1.0, 1.0])
    return [np.array(obs[2:4]), np.array([0.7 * side, -0.25]),
            np.array([0.7 * side, GATE_WAYPOINTS[1][1]]), np.array(GOAL)]


def run_demo(env, seed, cfg=DemoConfig()):
    """One scripted episode -> dict of arrays (obs (L+1,5), actions (L,2), stage (L+1,), progress,
    success)."""
    rng = np.random.default_rng(seed + 10_000)
    obs, info = env.reset(seed=seed)
    plan, wp = demo_plan(obs, rng), 0
    c = rng.uniform(cfg.speed_low, cfg.speed_high)
    O, A, Z, P = [obs], [], [info["stage"]], [info["progress"]]
    done = False
    while not done:
        while wp < len(plan) - 1 and np.linalg.norm(env.agent - plan[wp]) < cfg.waypoint_tol:
            wp += 1
        d = plan[wp] - env.agent
        a = c * d / max(np.linalg.norm(d), 1e-6) * min(1.0, np.linalg.norm(d) / STEP)
        a = np.clip(a + cfg.noise_std * rng.standard_normal(2), -1, 1)
        obs, r, term, trunc, info = env.step(a)
        O.append(obs)
        A.append(a)
        Z.append(info["stage"])
        P.append(info["progress"])
        done = term or trunc
    return {"obs": np.array(O, np.float32), "actions": np.array(A, np.float32),
            "stage": np.array(Z), "progress": np.array(P, np.float32),
            "success": bool(info["success"])}


def generate_demos(n_episodes, seed=0, cfg=DemoConfig()):
    env = ToyEnv()
    return [run_demo(env, seed * 100_000 + i, cfg) for i in range(n_episodes)]


# -------------------------------------------------------------------- analytical value
def chunk_end_position(p0, a_chunk):
    """Closed-form free-motion end point p_H = p_0 + STEP * sum_k a_k.
    p0 (..., 2), a_chunk (..., H, 2)."""
    return p0 + STEP * a_chunk.sum(dim=-2)


def stage_from_obs(obs):
    """Stage index (0 key, 1 gate, 2 goal) read off a batch of observations (B, 5) (torch)."""
    held = (obs[:, 0:2] - obs[:, 2:4]).norm(dim=-1) < 1e-5
    return held.long() + (held & (obs[:, 1] > GATE_Y)).long()


def stage_waypoints(obs):
    """Way-points w_j per sample: (B, 2 modes, 2). Unimodal stages repeat their single way-point."""
    B = obs.shape[0]
    stage = stage_from_obs(obs)
    key = obs[:, 2:4].unsqueeze(1).expand(B, 2, 2)
    gates = torch.tensor(GATE_WAYPOINTS, dtype=obs.dtype, device=obs.device).expand(B, 2, 2)
    goal = torch.tensor(GOAL, dtype=obs.dtype, device=obs.device).expand(B, 2, 2)
    s = stage.view(B, 1, 1)
    return torch.where(s == 0, key, torch.where(s == 1, gates, goal))


def analytic_q(obs, a_chunk):
    """Q_an(o, a) = -min_j ||p_H(o, a) - w_j||^2 (B,), differentiable in a_chunk (B, H, 2)
    (raw action units)."""
    p_end = chunk_end_position(obs[:, 0:2], a_chunk)
    d2 = ((p_end.unsqueeze(1) - stage_waypoints(obs)) ** 2).sum(-1)
    return -d2.min(dim=1).values


def analytic_q_grad(obs, a_chunk):
    """Closed-form dQ_an/da (B, H, 2): every step gets -2 STEP (p_H - w_j*)."""
    p_end = chunk_end_position(obs[:, 0:2], a_chunk)
    w = stage_waypoints(obs)
    j = ((p_end.unsqueeze(1) - w) ** 2).sum(-1).argmin(dim=1)
    w_star = w[torch.arange(obs.shape[0]), j]
    return (-2 * STEP * (p_end - w_star)).unsqueeze(1).expand_as(a_chunk)


# -------------------------------------------------------------------- Gymnasium registration
# idempotent: a second import or importlib.reload() registers nothing new
if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=f"{__name__}:ToyEnv")
