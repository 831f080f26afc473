"""Dual-arm AirPods assembly in MuJoCo (paper Sec. 4, Fig. 1 `fig:task_overview`).

Two 7-DoF Franka-like arms with parallel-jaw grippers assemble a charging case: the LEFT arm grasps
and holds the case, the RIGHT arm opens the lid, picks each pod from the tray and inserts it into
its pocket, closes the lid, then the LEFT arm places the case on the pad. Eight stages, in the order
of Table `tab:main_airpods`:

    1 grasp case   2 open case   3 grasp R pod   4 insert R pod
    5 grasp L pod  6 insert L pod  7 close case  8 place case

- Action (10,) in [-1, 1], per arm [dx, dy, dz, dyaw, gripper]: end-effector delta targets through
  damped-least-squares IK to joint position servos, at CONTROL_HZ = 10 Hz (SUBSTEPS mj_step calls a
  step). Out-of-range entries are clipped (info["action_clipped"]); NaN/inf or a wrong shape is a
  one-line ValueError.
- Observation: the state (48,) float32 (OBS_LAYOUT; the stage is not in it), "relative" (97,) with
  `relative_features`, or "pixels" (a dict of proprio and three cameras).
- info["stage"] 0..8 from the privileged detector `detect_stage`, info["stage_flags"] and
  info["stage_reached"] (8,) bools, info["success"]; success terminates, max_steps (600) truncates,
  reward = stage - previous stage.
- `Task` / TASKS: "standard" (1.5 mm pocket clearance) and "easy" (5 mm, wider grasp radii, half the
  reset randomisation), the task of train.py's CPU preset. AirPodsEnv(disturbance=...) adds one of
  DISTURBANCES (Table `tab:q2_disturbance`). An unstable simulation sets info["unstable"] and
  terminates.
- Gymnasium: importing this module registers `flowdpg/AirPods-v0` and `flowdpg/AirPodsEasy-v0`;
  render_mode "rgb_array". MUJOCO_GL defaults to egl, read by mujoco at import: import this module
  first.

The scene is an MJCF string built here (`build_mjcf`); nothing is downloaded. docs/airpods_env.md
gives the control choice, the tolerances, the grasp model (weld equalities, stated as a
simplification), the reset randomisation, each stage's condition, the disturbances, the instability
rule and rendering. The scripted demonstrator, datasets, media and the command line are in
airpods_scripted.py and airpods_demos.py.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import time
from dataclasses import dataclass

import gymnasium
import mujoco
import numpy as np
from gymnasium.spaces import Box, Dict

# --------------------------------------------------------------------------------------------------
# Constants (all SI units: m, rad, s, kg)
# --------------------------------------------------------------------------------------------------
CONTROL_HZ = 10
PHYSICS_DT = 0.002
SUBSTEPS = int(round(1.0 / (CONTROL_HZ * PHYSICS_DT)))  # 50
MAX_STEPS = 600
DPOS_SCALE = 0.02
DYAW_SCALE = 0.15
LEASH = 0.04
IK_ITERS = 1  # DLS iterations per control step, warm-started from the previous joint target
WORKSPACE_LO = np.array([0.20, -0.45, 0.008])
WORKSPACE_HI = np.array([0.80, 0.45, 0.50])
YAW_LIMIT = 2.0  # |yaw target| bound, rad (keeps joint 7 off its limits)
ACTION_DIM = 10
ARMS = ("left", "right")
ARM_BASE = {"left": (0.0, 0.25), "right": (0.0, -0.25)}

POD_HALF = (0.005, 0.011, 0.020)
CLEARANCE = 0.0015  # per side, pocket vs pod
CASE_X, CASE_Y, CASE_H = 0.065, 0.025, 0.050  # half length, half width, full height
CASE_FLOOR = 0.008  # pocket floor height in the case frame
SLOT_X = {"R": 0.035, "L": 0.0}  # pocket centres along the case x axis
CASE_GRASP_X = -0.045
LID_T = 0.003  # lid half thickness
HINGE = (0.0, CASE_Y, CASE_H)  # lid hinge in the case frame (front edge, away from the right arm)
TAB = (0.02, -(2 * CASE_Y + 0.006), LID_T)  # tab point in the lid frame; the lid opens about -x
LID_RANGE = (0.0, 1.92)
LID_OPEN_GOAL = 1.75
LID_OPEN_THRESH = 1.3
LID_CLOSED_THRESH = 0.05

TRAY_POS = (0.50, -0.12)
TRAY_TOP = 0.008
POD_TRAY_DY = {"R": -0.03, "L": 0.03}
CASE_INIT = (0.50, 0.08)
CASE_RAND_XY, CASE_RAND_YAW = 0.02, 0.25
POD_RAND_XY, POD_RAND_YAW = 0.01, 0.25
PLACE_POS = (0.40, 0.22)
PLACE_TOL = 0.03

OBJECTS = ("case", "pod_R", "pod_L", "lid")


@dataclass(frozen=True)
class Task:
    """Task difficulty: the pocket clearance, the grasp capture radius (times GRASP_RADIUS) and the
    reset randomisation. TASKS["standard"] is the task of the module docstring
    (docs/airpods_env.md); TASKS["easy"] is the variant the CPU training preset of train.py uses
    (why: docs/experiments.md)."""
    clearance: float = CLEARANCE        # m per side, pocket vs pod
    grasp_radius_scale: float = 1.0
    case_rand_xy: float = CASE_RAND_XY  # m, +- uniform
    case_rand_yaw: float = CASE_RAND_YAW
    pod_rand_xy: float = POD_RAND_XY
    pod_rand_yaw: float = POD_RAND_YAW


TASKS = {"standard": Task(),
         "easy": Task(clearance=0.005, grasp_radius_scale=2.0, case_rand_xy=0.01,
                      case_rand_yaw=0.12, pod_rand_xy=0.005, pod_rand_yaw=0.12)}


def get_task(task) -> Task:
    if isinstance(task, Task):
        return task
    if task not in TASKS:
        raise ValueError(f"task must be one of {tuple(TASKS)} or a Task, got {task!r}")
    return TASKS[task]
GRASP_RADIUS = {"case": 0.015, "pod_R": 0.012, "pod_L": 0.012, "lid": 0.012}
GRASP_YAW_TOL = np.deg2rad(25.0)
HELD_HALF_WIDTH = {"case": CASE_Y, "pod_R": POD_HALF[1], "pod_L": POD_HALF[1], "lid": TAB[2] * 2,
                   None: 0.0}
FINGER_OPEN = 0.04
UNSTABLE_QVEL = 100.0
_COS10, _COS30 = float(np.cos(np.deg2rad(10.0))), float(np.cos(np.deg2rad(30.0)))
_WARN_IDS = (int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQPOS),
             int(mujoco.mjtWarning.mjWARN_BADQVEL))

PANDA_RANGES = np.array([[-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973],
                         [-3.0718, -0.0698], [-2.8973, 2.8973], [-0.0175, 3.7525],
                         [-2.8973, 2.8973]])
PANDA_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
HOME_PINCH = {"left": (0.40, 0.22, 0.25), "right": (0.40, -0.22, 0.25)}
DISTURBANCES = ("regrasp", "reopen", "reinsert", "adapt_grasp")
DISTURBANCE_LABELS = {"regrasp": "Re-grasp (object replaced in tray)",  # Table q2_disturbance rows
                      "reopen": "Re-open/close (case state inverted)",
                      "reinsert": "Re-insert (pod dislodged)",
                      "adapt_grasp": "Adapt grasp (tray reshuffled mid-execution)"}
STAGE_NAMES = ("grasp_case", "open_case", "grasp_R_pod", "insert_R_pod",
               "grasp_L_pod", "insert_L_pod", "close_case", "place_case")

OBS_LAYOUT = {
    "left_pinch_pos": (0, 3), "left_yaw_sincos": (3, 5), "left_gripper": (5, 6),
    "left_qpos": (6, 13), "right_pinch_pos": (13, 16), "right_yaw_sincos": (16, 18),
    "right_gripper": (18, 19), "right_qpos": (19, 26),
    "case_pos": (26, 29), "case_quat": (29, 33), "lid_angle": (33, 34),
    "pod_R_pos": (34, 37), "pod_R_quat": (37, 41), "pod_L_pos": (41, 44), "pod_L_quat": (44, 48),
}
OBS_DIM = 48
PROPRIO_DIM = 26
OBS_MODES = ("state", "relative", "pixels")
REL_DIM = 49  # relative_features(obs).shape[-1]; obs_mode "relative" observes OBS_DIM + REL_DIM
ENV_IDS = {"flowdpg/AirPods-v0": "standard", "flowdpg/AirPodsEasy-v0": "easy"}  # Gymnasium id: task


# --------------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------------
def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def mat_yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def nearest_mod_pi(target: float, ref: float) -> float:
    """The angle congruent to `target` modulo pi that is closest to `ref` (grippers/pods are
    pi-symmetric)."""
    return ref + float(wrap(2 * (target - ref)) / 2)


def quat_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z), MuJoCo's order -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                    -1).reshape(*w.shape, 3, 3)


def relative_features(obs: np.ndarray) -> np.ndarray:
    """Object-relative features (..., REL_DIM) of state observations (..., OBS_DIM), computed from
    the observation alone with the scene's fixed geometry (the sites of build_mjcf), as robosuite's
    object observations are.  The observation mode "relative" appends them (what they do for a
    policy: docs/experiments.md).  Per arm (left, right): the pinch point minus the case grasp site,
    the lid tab and each pod's grasp site (4 x 3); per pod (R, L): its offset from its seat in the
    case frame (3) and its yaw relative to the case as sin/cos of twice the angle (2: the pods and
    pockets are pi-symmetric); the case's position relative to the place pad (3); per arm, the
    hand's yaw relative to the case and to each pod, sin/cos of twice the angle (3 x 2: the gripper
    is pi-symmetric).  24 + 10 + 3 + 12 = 49 numbers."""
    o = np.asarray(obs, np.float64)
    if o.shape[-1] != OBS_DIM:
        raise ValueError(f"relative_features expects state observations (..., {OBS_DIM}), got "
                         f"{o.shape}")
    L = OBS_LAYOUT
    col = lambda k: o[..., L[k][0]:L[k][1]]
    cp, Rc = col("case_pos"), quat_mat(col("case_quat"))
    world = lambda R, p, local: p + np.einsum("...ij,...j->...i", R,
                                              np.broadcast_to(local, p.shape))
    th = col("lid_angle")[..., 0]
    c, s = np.cos(th), np.sin(th)  # lid frame: rotx(-theta) about HINGE
    tab_local = np.stack([np.full_like(th, TAB[0]), HINGE[1] + c * TAB[1] + s * TAB[2],
                          HINGE[2] - s * TAB[1] + c * TAB[2]], -1)
    sites = [world(Rc, cp, np.array([CASE_GRASP_X, 0.0, CASE_H / 2])), world(Rc, cp, tab_local)]
    Rp = {k: quat_mat(col(f"pod_{k}_quat")) for k in ("R", "L")}
    sites += [world(Rp[k], col(f"pod_{k}_pos"), np.array([0.0, 0.0, 0.01])) for k in ("R", "L")]
    yaw = lambda R: np.arctan2(R[..., 1, 0], R[..., 0, 0])
    out = []
    for arm in ARMS:
        out += [col(f"{arm}_pinch_pos") - p for p in sites]
    for k in ("R", "L"):
        # Rc^T (p - c): the case frame
        rel = np.einsum("...ji,...j->...i", Rc, col(f"pod_{k}_pos") - cp)
        out += [rel - np.array([SLOT_X[k], 0.0, CASE_FLOOR + POD_HALF[2]])]
        d = 2 * (yaw(Rp[k]) - yaw(Rc))
        out += [np.stack([np.sin(d), np.cos(d)], -1)]
    out += [cp - np.array([PLACE_POS[0], PLACE_POS[1], 0.0])]
    for arm in ARMS:
        sc = col(f"{arm}_yaw_sincos")
        hy = np.arctan2(sc[..., 0], sc[..., 1])
        for R in (Rc, Rp["R"], Rp["L"]):
            d = 2 * (hy - yaw(R))
            out += [np.stack([np.sin(d), np.cos(d)], -1)]
    return np.concatenate(out, -1).astype(np.float32)


def _f(*v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


# --------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------
def _arm_xml(p: str, base, rgba: str) -> str:
    """Franka Panda kinematic chain (public joint layout of the Panda; link offsets
    0.333/0.316/0.0825/0.384/
    0.088/0.107 m), primitive geoms, gravity compensated, non-colliding."""
    bx, by = base
    seg = lambda a, b, r=0.045: f'<geom type="capsule" fromto="{_f(*a, *b)}" size="{r}"/>'
    j = lambda i: f'<joint name="{p}j{i}" range="{_f(*PANDA_RANGES[i - 1])}"/>'
    return (f"""
  <body name="{p}link0" pos="{_f(bx, by, 0)}" childclass="arm">
    <geom type="cylinder" size="0.07 0.06" pos="0 0 0.06" rgba="{rgba}"/>
    <body name="{p}link1" pos="0 0 0.333" gravcomp="1">
      {j(1)}<inertial pos="0 0 -0.07" mass="4.97" diaginertia="0.70 0.70 0.01"/>
      {seg((0, 0, -0.21), (0, 0, 0), 0.06)}
      <body name="{p}link2" quat="1 -1 0 0" gravcomp="1">
        {j(2)}<inertial pos="0 -0.07 0" mass="0.65" diaginertia="0.008 0.03 0.028"/>
        {seg((0, 0, 0), (0, -0.316, 0), 0.055)}
        <body name="{p}link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
          {j(3)}<inertial pos="0.04 0.03 -0.07" mass="3.23" diaginertia="0.04 0.036 0.01"/>
          {seg((0, 0, 0), (0.0825, 0, 0), 0.05)}
          <body name="{p}link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
            {j(4)}<inertial pos="-0.05 0.1 0" mass="3.59" diaginertia="0.03 0.025 0.015"/>
            {seg((0, 0, 0), (-0.0825, 0.384, 0), 0.05)}
            <body name="{p}link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
              {j(5)}<inertial pos="0 0.04 -0.1" mass="1.23" diaginertia="0.035 0.03 0.008"/>
              <geom type="sphere" size="0.05"/>
              <body name="{p}link6" quat="1 1 0 0" gravcomp="1">
                {j(6)}<inertial pos="0.06 -0.01 0" mass="1.67" diaginertia="0.002 0.004 0.005"/>
                {seg((0, 0, 0), (0.088, 0, 0), 0.045)}
                <body name="{p}link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                  {j(7)}<inertial pos="0 0 0.08" mass="0.74" diaginertia="0.01 0.01 0.01"/>
                  <geom type="cylinder" size="0.04 0.03" pos="0 0 0.06" rgba="{rgba}"/>
                  <body name="{p}hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                    <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                    <geom type="box" size="0.02 0.09 0.025" pos="0 0 0.03"/>
                    <site name="{p}pinch" pos="0 0 0.1034" size="0.004" rgba="1 0 0 1" group="4"/>
                    <camera name="{p}wrist" pos="0.07 0 0.01" xyaxes="0 -1 0 -0.97 0 0.24"
                           fovy="75"/>
                    <body name="{p}finger_a" pos="0 0 0.0584" gravcomp="1">
                      <joint name="{p}fa" type="slide" axis="0 1 0" range="0 0.04" damping="2"
                            armature="0.01"/>
                      <geom type="box" size="0.009 0.004 0.026" pos="0 0.004 0.026" mass="0.02"
                           rgba="0.2 0.2 0.2 1"/>
                    </body>
                    <body name="{p}finger_b" pos="0 0 0.0584" gravcomp="1">
                      <joint name="{p}fb" type="slide" axis="0 -1 0" range="0 0.04" damping="2"
                            armature="0.01"/>
                      <geom type="box" size="0.009 0.004 0.026" pos="0 0.004 0.026"
                           quat="0 0 0 1" mass="0.02"
                            rgba="0.2 0.2 0.2 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>""")


def _case_xml(clearance: float = CLEARANCE) -> str:
    X, Y, H, F = CASE_X, CASE_Y, CASE_H, CASE_FLOOR
    px, py = POD_HALF[0] + clearance, POD_HALF[1] + clearance
    wz, wh = (H + F) / 2, (H - F) / 2
    g = 'rgba="0.93 0.93 0.95 1" mass="0.008" class="obj"'
    walls = [f'<geom type="box" size="{_f(X, Y, F / 2)}" pos="{_f(0, 0, F / 2)}" {g}/>',
             f'<geom type="box" size="{_f(X, (Y - py) / 2, wh)}" '
             f'pos="{_f(0, (Y + py) / 2, wz)}" {g}/>',
             f'<geom type="box" size="{_f(X, (Y - py) / 2, wh)}" '
             f'pos="{_f(0, -(Y + py) / 2, wz)}" {g}/>']
    xs = sorted(SLOT_X.values())
    edges = [-X] + [e for s in xs for e in (s - px, s + px)] + [X]
    for x0, x1 in zip(edges[0::2], edges[1::2]):
        walls.append(f'<geom type="box" size="{_f((x1 - x0) / 2, py, wh)}" '
                     f'pos="{_f((x0 + x1) / 2, 0, wz)}" {g}/>')
    sx, sy = CASE_INIT
    return (f"""
  <body name="case" pos="{_f(sx, sy, 0)}">
    <freejoint name="case_free"/>
    {''.join(walls)}
    <site name="case_grasp" pos="{_f(CASE_GRASP_X, 0, H / 2)}" size="0.003" group="4"/>
    <site name="slot_R" pos="{_f(SLOT_X['R'], 0, F)}" size="0.003" group="4"/>
    <site name="slot_L" pos="{_f(SLOT_X['L'], 0, F)}" size="0.003" group="4"/>
    <body name="lid" pos="{_f(*HINGE)}">
      <joint name="lid_hinge" type="hinge" axis="-1 0 0" range="{_f(*LID_RANGE)}" limited="true"
             frictionloss="0.02" damping="0.002" armature="0.0002"/>
      <geom type="box" size="{_f(X, Y, LID_T)}" pos="{_f(0, -Y, LID_T)}" mass="0.012"
           rgba="0.85 0.85 0.9 1"
            class="obj"/>
      <geom type="box" size="{_f(0.008, 0.006, LID_T)}" pos="{_f(*TAB)}" mass="0.001"
           rgba="0.3 0.5 0.9 1"
            class="obj"/>
      <site name="lid_tab" pos="{_f(*TAB)}" size="0.003" group="4"/>
    </body>
  </body>""")


def _pod_xml(side: str) -> str:
    x, y = TRAY_POS[0], TRAY_POS[1] + POD_TRAY_DY[side]
    rgba = "0.98 0.98 0.98 1" if side == "R" else "0.98 0.92 0.80 1"
    return (f"""
  <body name="pod_{side}" pos="{_f(x, y, TRAY_TOP + POD_HALF[2])}">
    <freejoint name="pod_{side}_free"/>
    <geom name="pod_{side}_geom" type="box" size="{_f(*POD_HALF)}" mass="0.01" rgba="{rgba}"
         class="obj"/>
    <site name="pod_{side}_grasp" pos="0 0 0.01" size="0.003" group="4"/>
  </body>""")


def _look_at(pos, target):
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return _f(*x, *y)


def build_mjcf(clearance: float = CLEARANCE) -> str:
    """The whole scene as an MJCF string (table, tray, target pad, case with pockets and lid, pods,
    two arms, grasp equalities, cameras)."""
    eqs = []
    for arm in ARMS:
        for obj in ("case", "pod_R", "pod_L"):
            eqs.append(f'<weld name="{arm}_{obj}" body1="{arm}_hand" body2="{obj}" active="false" '
                       f'relpose="0 0 0 1 0 0 0" solref="0.004 1" solimp="0.99 0.995 0.001"/>')
        eqs.append(f'<connect name="{arm}_lid" body1="{arm}_hand" body2="lid" anchor="0 0 0" '
                   f'active="false" solref="0.02 1"/>')
    acts = []
    for arm in ARMS:
        for i in range(1, 8):
            kp = 1500 if i <= 4 else 600
            acts.append(f'<position name="{arm}_a{i}" joint="{arm}_j{i}" kp="{kp}" dampratio="1" '
                        f'ctrlrange="{_f(*PANDA_RANGES[i - 1])}"/>')
        for fj in ("fa", "fb"):
            acts.append(f'<position name="{arm}_{fj}" joint="{arm}_{fj}" kp="300" dampratio="1" '
                        f'ctrlrange="0 0.04"/>')
    tx, ty = TRAY_POS
    return (f"""<mujoco model="airpods_dual_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="pyramidal"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
  <default>
    <default class="arm"><geom contype="0" conaffinity="0" group="1"
                              rgba="0.92 0.92 0.94 1" density="0"/>
      <joint damping="5" armature="0.1"/></default>
    <default class="obj"><geom friction="0.4 0.005 0.0001" solref="0.004 1" condim="3"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3"
            width="256" height="256"/>
    <material name="wood" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <camera name="front" pos="0.95 0 0.85" xyaxes="{_look_at((0.95, 0, 0.85), (0.5, 0, 0.0))}"
           fovy="45"/>
    <camera name="top" pos="0.5 0 1.1" xyaxes="0 1 0 -1 0 0" fovy="45"/>
    <geom name="table" type="box" size="0.6 0.7 0.02" pos="0.45 0 -0.02" material="wood"/>
    <geom name="tray" type="box" size="0.045 0.065 {TRAY_TOP / 2}" pos="{_f(tx, ty, TRAY_TOP / 2)}"
          rgba="0.2 0.3 0.35 1" class="obj"/>
    <geom name="place_pad" type="box" size="0.06 0.035 0.0005" pos="{_f(*PLACE_POS, 0.0005)}"
         rgba="0.2 0.8 0.3 0.6"
          contype="0" conaffinity="0"/>
    {_arm_xml('left_', ARM_BASE['left'], '0.35 0.35 0.4 1')}
    {_arm_xml('right_', ARM_BASE['right'], '0.35 0.35 0.4 1')}
    {_case_xml(clearance)}
    {_pod_xml('R')}
    {_pod_xml('L')}
  </worldbody>
  <equality>{''.join(eqs)}</equality>
  <actuator>{''.join(acts)}</actuator>
</mujoco>""")


# --------------------------------------------------------------------------------------------------
# Privileged stage detector
# --------------------------------------------------------------------------------------------------
@dataclass
class StageInfo:
    stage: int  # number of completed stages, 0..8
    flags: np.ndarray  # (8,) bool, stages complete in this state
    predicates: dict


class _Ids:
    """Integer ids of everything the env and the detector read."""

    def __init__(self, m: mujoco.MjModel):
        n = lambda t, s: mujoco.mj_name2id(m, t, s)
        B, J, S, E, A = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT,
                         mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_EQUALITY,
                         mujoco.mjtObj.mjOBJ_ACTUATOR)
        self.body = {k: n(B, k) for k in ("case", "pod_R", "pod_L", "lid", "left_hand",
                                          "right_hand")}
        self.site = {k: n(S, k) for k in ("case_grasp", "pod_R_grasp", "pod_L_grasp", "lid_tab",
                                          "left_pinch", "right_pinch", "slot_R", "slot_L")}
        self.eq = {(a, o): n(E, f"{a}_{o}") for a in ARMS for o in OBJECTS}
        self.arm_jnt = np.array([[n(J, f"{a}_j{i}") for i in range(1, 8)] for a in ARMS])
        self.arm_qadr = m.jnt_qposadr[self.arm_jnt]
        self.arm_dadr = m.jnt_dofadr[self.arm_jnt]
        self.finger_qadr = np.array([[m.jnt_qposadr[n(J, f"{a}_{f}")] for f in ("fa", "fb")]
                                     for a in ARMS])
        self.arm_act = np.array([[n(A, f"{a}_a{i}") for i in range(1, 8)] for a in ARMS])
        self.finger_act = np.array([[n(A, f"{a}_{f}") for f in ("fa", "fb")] for a in ARMS])
        self.lid_qadr = m.jnt_qposadr[n(J, "lid_hinge")]
        self.free_qadr = {k: m.jnt_qposadr[n(J, f"{k}_free")] for k in ("case", "pod_R", "pod_L")}
        self.free_dadr = {k: m.jnt_dofadr[n(J, f"{k}_free")] for k in ("case", "pod_R", "pod_L")}
        self.cams = {k: n(mujoco.mjtObj.mjOBJ_CAMERA, k)
                     for k in ("front", "left_wrist", "right_wrist", "top")}


def held_by(d: mujoco.MjData, ids: _Ids, obj: str) -> str | None:
    for a in ARMS:
        if d.eq_active[ids.eq[(a, obj)]]:
            return a
    return None


def pod_in_case(d: mujoco.MjData, ids: _Ids, side: str) -> np.ndarray:
    """R pod / L pod centre in the case frame minus its seated position (pocket centre, pod on the
    floor)."""
    Rc = d.xmat[ids.body["case"]].reshape(3, 3)
    rel = Rc.T @ (d.xpos[ids.body[f"pod_{side}"]] - d.xpos[ids.body["case"]])
    return rel - np.array([SLOT_X[side], 0.0, CASE_FLOOR + POD_HALF[2]])


def pod_seated(d: mujoco.MjData, ids: _Ids, side: str, clearance: float = CLEARANCE) -> bool:
    """Pod inside its pocket: laterally within the clearance (+1 mm), bottom within 6 mm of the
    pocket floor, and parallel to the case (< 10 deg)."""
    e = pod_in_case(d, ids, side)
    zc = d.xmat[ids.body["case"]].reshape(3, 3)[:, 2]
    zp = d.xmat[ids.body[f"pod_{side}"]].reshape(3, 3)[:, 2]
    return bool(abs(e[0]) < clearance + 0.001 and abs(e[1]) < clearance + 0.001
                and -0.002 < e[2] < 0.006 and float(zc @ zp) > _COS10)


def detect_stage(m: mujoco.MjModel, d: mujoco.MjData, ids: _Ids,
                 clearance: float = CLEARANCE) -> StageInfo:
    """Privileged stage detector: reads only sim state (poses, lid angle, active grasp equalities).
    Call after mj_forward / mj_step (uses d.xpos, d.xmat)."""
    lid = float(d.qpos[ids.lid_qadr])
    cb = ids.body["case"]
    case_held = held_by(d, ids, "case") is not None
    lid_open, lid_closed = lid > LID_OPEN_THRESH, lid < LID_CLOSED_THRESH
    r_held, l_held = held_by(d, ids, "pod_R") is not None, held_by(d, ids, "pod_L") is not None
    r_in, l_in = pod_seated(d, ids, "R", clearance), pod_seated(d, ids, "L", clearance)
    upright = float(d.xmat[cb][8]) > _COS10
    placed = (not case_held and upright and float(d.xpos[cb][2]) < 0.004
              and float(np.hypot(*(d.xpos[cb][:2] - np.array(PLACE_POS)))) < PLACE_TOL)
    C = [True,
         case_held,
         case_held and lid_open,
         case_held and lid_open and r_held and not r_in,
         case_held and not lid_closed and r_in,
         case_held and not lid_closed and r_in and l_held and not l_in,
         case_held and not lid_closed and r_in and l_in,
         case_held and lid_closed and r_in and l_in,
         lid_closed and r_in and l_in and placed]
    stage = max(k for k, c in enumerate(C) if c)
    flags = np.arange(8) < stage
    pred = dict(case_held=case_held, lid_angle=lid, lid_open=lid_open, lid_closed=lid_closed,
                r_held=r_held, l_held=l_held, r_seated=r_in, l_seated=l_in, case_placed=placed)
    return StageInfo(stage, flags, pred)


# --------------------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------------------
class AirPodsEnv(gymnasium.Env):
    """Gymnasium env: reset(seed=, options=) -> (obs, info); step(a) -> (obs, reward, terminated,
    truncated, info). render() -> the front camera frame, for render_mode "rgb_array" and None alike
    (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, obs_mode: str = "state", image_size: int = 96, max_steps: int = MAX_STEPS,
                 disturbance: str | None = None, render_size: tuple[int, int] = (480, 640),
                 task="standard", render_mode: str | None = None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if disturbance is not None and disturbance not in DISTURBANCES:
            raise ValueError(f"disturbance must be one of {DISTURBANCES} or None, got "
                             f"{disturbance!r}")
        if int(max_steps) <= 0:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        self.obs_mode, self.image_size, self.max_steps = obs_mode, int(image_size), int(max_steps)
        self.disturbance, self.render_size, self.task = (disturbance, tuple(render_size),
                                                         get_task(task))
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.task.clearance))
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self.ids = _Ids(self.model)
        self._renderers: dict = {}
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._q_lo = PANDA_RANGES[:, 0] + 0.01
        self._q_hi = PANDA_RANGES[:, 1] - 0.01
        self._pinch_sid = np.array([self.ids.site["left_pinch"], self.ids.site["right_pinch"]])
        self._obj_bid = np.array([self.ids.body[k] for k in ("case", "pod_R", "pod_L")])
        self.action_space = Box(-np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32))
        if obs_mode != "pixels":
            n = OBS_DIM + (REL_DIM if obs_mode == "relative" else 0)
            self.observation_space = Box(np.full(n, -np.inf, np.float32),
                                         np.full(n, np.inf, np.float32))
        else:
            S = self.image_size
            cams = {k: Box(0, 255, (S, S, 3), np.uint8)
                    for k in ("front", "wrist_left", "wrist_right")}
            self.observation_space = Dict({"state": Box(np.full(PROPRIO_DIM, -np.inf, np.float32),
                                                        np.full(PROPRIO_DIM, np.inf, np.float32)),
                                           **cams})
        self._home = self._solve_home()
        self._needs_reset = True
        self.physics_time = 0.0  # seconds spent inside mj_step (for bench_airpods_env.py)

    # ---------------- kinematics / IK ----------------
    def _target_rot(self, yaw: float) -> np.ndarray:
        # rotz(yaw) @ diag(1, -1, -1): gripper z down, yaw about world z
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])

    def _ik_iterate(self, q: np.ndarray, p_t: np.ndarray, yaw_t: np.ndarray, iters: int,
                    null_gain: float = 0.05) -> np.ndarray:
        """DLS IK on the scratch MjData for both arms at once. q (2,7) warm start -> (2,7) joint
        targets. dq = J^T (J J^T + lam^2 I)^-1 e  +  (I - J^+ J) k (q_home - q), e = [position
        error, rotation error]."""
        m, sd, ids = self.model, self._scratch, self.ids
        q = q.copy()
        lam2I = 0.03 ** 2 * np.eye(6)
        J = np.empty((6, 7))
        e = np.empty(6)
        rhs = np.empty((6, 8))
        Rts = [self._target_rot(y) for y in yaw_t]
        for _ in range(iters):
            sd.qpos[ids.arm_qadr.ravel()] = q.ravel()
            mujoco.mj_kinematics(m, sd)
            mujoco.mj_comPos(m, sd)
            for i in range(2):
                sid = self._pinch_sid[i]
                # rotation error, small-angle axis * sin(angle)
                M = Rts[i] @ sd.site_xmat[sid].reshape(3, 3).T
                e[:3] = p_t[i] - sd.site_xpos[sid]
                e[3] = 0.5 * (M[2, 1] - M[1, 2])
                e[4] = 0.5 * (M[0, 2] - M[2, 0])
                e[5] = 0.5 * (M[1, 0] - M[0, 1])
                mujoco.mj_jacSite(m, sd, self._jacp, self._jacr, sid)
                dadr = ids.arm_dadr[i]
                J[:3] = self._jacp[:, dadr]
                J[3:] = self._jacr[:, dadr]
                rhs[:, 0] = e
                rhs[:, 1:] = J
                A = np.linalg.solve(J @ J.T + lam2I, rhs)
                dq = J.T @ A[:, 0]
                if null_gain:
                    n = null_gain * (self._home[i] - q[i])
                    dq += n - J.T @ (A[:, 1:] @ n)
                q[i] = np.clip(q[i] + dq, self._q_lo, self._q_hi)
        return q

    def _solve_home(self) -> np.ndarray:
        q = np.stack([PANDA_HOME, PANDA_HOME])
        p = np.array([HOME_PINCH[a] for a in ARMS])
        q = self._ik_iterate(q, p, np.zeros(2), iters=200, null_gain=0.0)
        sd = self._scratch
        sd.qpos[self.ids.arm_qadr.ravel()] = q.ravel()
        mujoco.mj_kinematics(self.model, sd)
        for i, a in enumerate(ARMS):
            err = np.linalg.norm(sd.site_xpos[self.ids.site[f"{a}_pinch"]] - p[i])
            if err > 1e-3:
                raise RuntimeError(f"home IK failed for {a} arm (error {err:.4f} m)")
        return q

    # -------------- state access (privileged; used by detector, demonstrator, tests) --------------
    def pinch_pose(self, i: int) -> tuple[np.ndarray, float]:
        sid = self.ids.site[f"{ARMS[i]}_pinch"]
        return self.data.site_xpos[sid].copy(), mat_yaw(self.data.site_xmat[sid].reshape(3, 3))

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.ids.body[name]
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.ids.site[name]].copy()

    def lid_angle(self) -> float:
        return float(self.data.qpos[self.ids.lid_qadr])

    def held(self, i: int) -> str | None:
        for o in OBJECTS:
            if self.data.eq_active[self.ids.eq[(ARMS[i], o)]]:
                return o
        return None

    def lid_tab_world(self, theta: float) -> np.ndarray:
        cp, Rc = self.body_pose("case")
        return cp + Rc @ (np.array(HINGE) + rotx(-theta) @ np.array(TAB))

    def slot_world(self, side: str) -> tuple[np.ndarray, float]:
        """Seated pod-centre position of a slot in the world, and the case yaw."""
        cp, Rc = self.body_pose("case")
        return cp + Rc @ np.array([SLOT_X[side], 0.0, CASE_FLOOR + POD_HALF[2]]), mat_yaw(Rc)

    def stage_info(self) -> StageInfo:
        return detect_stage(self.model, self.data, self.ids, self.task.clearance)

    # ---------------- scene editing (reset, disturbances, tests) ----------------
    def set_object_pose(self, name: str, pos, quat=None, yaw: float | None = None):
        """Teleport a free object (case, pod_R, pod_L); zero its velocity. Call forward()
        afterwards."""
        qa, da = self.ids.free_qadr[name], self.ids.free_dadr[name]
        if quat is None:
            quat = yaw_quat(0.0 if yaw is None else yaw)
        self.data.qpos[qa:qa + 3] = pos
        self.data.qpos[qa + 3:qa + 7] = np.asarray(quat) / np.linalg.norm(quat)
        self.data.qvel[da:da + 6] = 0.0

    def set_lid(self, angle: float):
        self.data.qpos[self.ids.lid_qadr] = angle
        self.data.qvel[self.model.jnt_dofadr[self.model.body_jntadr[self.ids.body["lid"]]]] = 0.0

    def forward(self):
        mujoco.mj_forward(self.model, self.data)

    def attach(self, i: int, obj: str):
        """Activate the grasp equality arm i <-> obj, keeping the current relative pose."""
        m, d, ids = self.model, self.data, self.ids
        eq = ids.eq[(ARMS[i], obj)]
        b1, b2 = ids.body[f"{ARMS[i]}_hand"], ids.body[obj]
        p1, R1 = d.xpos[b1], d.xmat[b1].reshape(3, 3)
        if obj == "lid":
            w = d.site_xpos[ids.site["lid_tab"]]
            R2 = d.xmat[b2].reshape(3, 3)
            m.eq_data[eq, 0:3] = R1.T @ (w - p1)
            m.eq_data[eq, 3:6] = R2.T @ (w - d.xpos[b2])
        else:
            q1inv = np.empty(4)
            mujoco.mju_negQuat(q1inv, d.xquat[b1])
            qrel = np.empty(4)
            mujoco.mju_mulQuat(qrel, q1inv, d.xquat[b2])
            m.eq_data[eq, 0:3] = 0.0
            m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - p1)
            m.eq_data[eq, 6:10] = qrel
            m.eq_data[eq, 10] = 1.0
            m.eq_data[eq, 11] = 0.0
        d.eq_active[eq] = 1
        self._grip_closed[i] = True

    def detach(self, i: int):
        for o in OBJECTS:
            self.data.eq_active[self.ids.eq[(ARMS[i], o)]] = 0

    def _graspable(self, i: int) -> str | None:
        d, ids = self.data, self.ids
        pinch = d.site_xpos[ids.site[f"{ARMS[i]}_pinch"]]
        Rh = d.site_xmat[ids.site[f"{ARMS[i]}_pinch"]].reshape(3, 3)
        for obj, site in (("pod_R", "pod_R_grasp"), ("pod_L", "pod_L_grasp"),
                          ("case", "case_grasp"), ("lid", "lid_tab")):
            if held_by(d, ids, obj) is not None:
                continue
            if (np.linalg.norm(d.site_xpos[ids.site[site]] - pinch)
                    > GRASP_RADIUS[obj] * self.task.grasp_radius_scale):
                continue
            if obj != "lid":
                Ro = d.xmat[ids.body[obj]].reshape(3, 3)
                if Ro[2, 2] < _COS30:
                    continue  # not upright: no top-down grasp
                if abs(float(Rh[:, 1] @ Ro[:, 0])) > np.sin(GRASP_YAW_TOL):
                    continue  # finger axis not along the object's y (grasp) axis
            return obj
        return None

    # ---------------- gym API ----------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        # Gymnasium seeding; np_random(seed) is the stream of np.random.default_rng(seed)
        super().reset(seed=seed)
        rng = self.np_random
        m, d, ids = self.model, self.data, self.ids
        mujoco.mj_resetData(m, d)
        for i in range(2):
            d.qpos[ids.arm_qadr[i]] = self._home[i]
            d.ctrl[ids.arm_act[i]] = self._home[i]
            d.qpos[ids.finger_qadr[i]] = FINGER_OPEN
            d.ctrl[ids.finger_act[i]] = FINGER_OPEN
        d.eq_active[:] = 0
        tk = self.task
        cx, cy = np.array(CASE_INIT) + rng.uniform(-tk.case_rand_xy, tk.case_rand_xy, 2)
        self.set_object_pose("case", (cx, cy, 0.0),
                             yaw=rng.uniform(-tk.case_rand_yaw, tk.case_rand_yaw))
        self.set_lid(0.0)
        for side in ("R", "L"):
            self._place_pod_in_tray(side, side, rng)
        mujoco.mj_forward(m, d)
        self._grip_closed = np.zeros(2, bool)
        self._q_cmd = self._home.copy()
        mujoco.mj_step(m, d, nstep=25)  # settle contacts
        self._p_cmd = np.stack([self.pinch_pose(i)[0] for i in range(2)])
        self._yaw_cmd = np.array([self.pinch_pose(i)[1] for i in range(2)])
        self._warn0 = self._warn_count()
        self._t = 0
        self._unstable = False
        self._needs_reset = False
        self._disturbed = False
        self._disturb_step = -1
        si = self.stage_info()
        self._stage = si.stage
        self._reached = si.flags.copy()
        self._max_stage = si.stage
        return self._obs(), self._info(si, False)

    def _place_pod_in_tray(self, side: str, spot: str, rng: np.random.Generator):
        tk = self.task
        x = TRAY_POS[0] + rng.uniform(-tk.pod_rand_xy, tk.pod_rand_xy)
        y = TRAY_POS[1] + POD_TRAY_DY[spot] + rng.uniform(-tk.pod_rand_xy, tk.pod_rand_xy)
        self.set_object_pose(f"pod_{side}", (x, y, TRAY_TOP + POD_HALF[2] + 0.0005),
                             yaw=rng.uniform(-tk.pod_rand_yaw, tk.pod_rand_yaw))

    def check_action(self, action) -> tuple[np.ndarray, bool]:
        """Validate an action: ValueError on wrong shape / non-finite; clip to [-1, 1] (returns
        clipped flag)."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"action must be a numeric array of shape ({ACTION_DIM},): "
                             f"{e}") from None
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf at indices "
                             f"{np.flatnonzero(~np.isfinite(a)).tolist()}")
        c = np.clip(a, -1.0, 1.0)
        return c, bool(np.any(c != a))

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()" if not self._unstable else
                               "simulation went unstable; call reset() before step()")
        a, clipped = self.check_action(action)
        m, d, ids = self.model, self.data, self.ids
        # 1) integrate Cartesian targets (both arms), clamp to workspace, leash to the measured
        # pinch point
        U = a.reshape(2, 5)
        p_meas = d.site_xpos[self._pinch_sid]
        p = np.clip(self._p_cmd + U[:, :3] * DPOS_SCALE, WORKSPACE_LO, WORKSPACE_HI)
        off = p - p_meas
        n = np.sqrt((off * off).sum(1, keepdims=True))
        self._p_cmd = np.where(n <= LEASH, p, p_meas + off * (LEASH / np.maximum(n, 1e-12)))
        self._yaw_cmd = np.clip(self._yaw_cmd + U[:, 3] * DYAW_SCALE, -YAW_LIMIT, YAW_LIMIT)
        for i in range(2):
            # 2) gripper / grasp equalities
            close = U[i, 4] > 0.0
            if close and not self._grip_closed[i]:
                obj = self._graspable(i)
                if obj is not None:
                    self.attach(i, obj)
            elif not close and self._grip_closed[i]:
                self.detach(i)
            self._grip_closed[i] = close
            width = FINGER_OPEN if not close else HELD_HALF_WIDTH[self.held(i)]
            d.ctrl[ids.finger_act[i]] = width
        # 3) IK -> joint position targets
        self._q_cmd = self._ik_iterate(self._q_cmd, self._p_cmd, self._yaw_cmd, iters=IK_ITERS)
        d.ctrl[ids.arm_act.ravel()] = self._q_cmd.ravel()
        # 4) physics
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, nstep=SUBSTEPS)
        self.physics_time += time.perf_counter() - t0
        self._t += 1
        unstable = self._check_unstable()
        si = self.stage_info()
        if not unstable:  # an exploded state must not count as progress
            self._reached |= si.flags
            self._max_stage = max(self._max_stage, si.stage)
            if self._maybe_disturb(si):
                si = self.stage_info()
        reward = float(si.stage - self._stage) if not unstable else 0.0
        self._stage = si.stage
        success = si.stage == 8 and not unstable
        terminated = bool(success or unstable)
        truncated = bool(self._t >= self.max_steps and not terminated)
        if unstable:
            self._unstable = True
            self._needs_reset = True
        info = self._info(si, clipped)
        return self._obs(), reward, terminated, truncated, info

    def _warn_count(self) -> int:
        w = self.data.warning
        return (int(w[_WARN_IDS[0]].number) + int(w[_WARN_IDS[1]].number)
                + int(w[_WARN_IDS[2]].number))

    def _check_unstable(self) -> bool:
        d = self.data
        vmax = float(np.max(np.abs(d.qvel)))
        ok = vmax < UNSTABLE_QVEL and np.isfinite(np.sum(d.qpos))  # NaN fails both comparisons
        return bool(not ok or self._warn_count() > self._warn0)

    def _info(self, si: StageInfo, clipped: bool) -> dict:
        return {"stage": si.stage, "stage_flags": si.flags.copy(),
                "stage_reached": self._reached.copy(), "max_stage": self._max_stage,
                "success": bool(si.stage == 8 and not self._unstable),
                "unstable": bool(self._unstable), "action_clipped": clipped,
                "held": (self.held(0), self.held(1)), "lid_angle": si.predicates["lid_angle"],
                "disturbance": self.disturbance, "disturbance_fired": self._disturbed,
                "disturbance_step": self._disturb_step, "t": self._t}

    # ---------------- disturbances ----------------
    def _maybe_disturb(self, st: StageInfo) -> bool:
        """Fire the configured disturbance once, when its trigger condition holds. Returns True if
        it fired."""
        if self.disturbance is None or self._disturbed:
            return False
        d, ids, rng = self.data, self.ids, self.np_random
        fire = False
        if self.disturbance == "regrasp":
            arm = held_by(d, ids, "pod_R")
            if (st.stage >= 3 and arm is not None
                    and self.body_pose("pod_R")[0][2] > TRAY_TOP + POD_HALF[2] + 0.03):
                self.detach(ARMS.index(arm))
                self._place_pod_in_tray("R", "R", rng)
                fire = True
        elif self.disturbance == "reopen":
            if st.stage >= 2 and held_by(d, ids, "lid") is None and st.predicates["lid_open"]:
                self.set_lid(0.0)
                fire = True
        elif self.disturbance == "reinsert":
            if st.stage >= 4 and held_by(d, ids, "pod_R") is None and st.predicates["r_seated"]:
                cp, Rc = self.body_pose("case")
                p = cp + Rc @ np.array([SLOT_X["R"], -0.07, 0.0])
                self.set_object_pose("pod_R", (p[0], p[1], POD_HALF[2] + 0.0005), yaw=mat_yaw(Rc))
                fire = True
        elif self.disturbance == "adapt_grasp":
            if st.stage == 2:
                pod = self.body_pose("pod_R")[0]
                for i in range(2):
                    if (self.held(i) is None
                            and np.linalg.norm(self.pinch_pose(i)[0][:2] - pod[:2]) < 0.10):
                        self._place_pod_in_tray("R", "L", rng)
                        self._place_pod_in_tray("L", "R", rng)
                        fire = True
                        break
        if fire:
            self._disturbed, self._disturb_step = True, self._t
            mujoco.mj_forward(self.model, self.data)
        return fire

    # ---------------- observations / rendering ----------------
    def _state_vector(self) -> np.ndarray:
        """The (48,) state observation, layout OBS_LAYOUT (gathered with precomputed index
        arrays)."""
        d, ids = self.data, self.ids
        out = np.empty(OBS_DIM, np.float64)
        sx = d.site_xmat[self._pinch_sid]  # (2, 9): yaw of the hand x axis = atan2(R10, R00)
        yaw = np.arctan2(sx[:, 3], sx[:, 0])
        arm = out[:26].reshape(2, 13)
        arm[:, 0:3] = d.site_xpos[self._pinch_sid]
        arm[:, 3] = np.sin(yaw)
        arm[:, 4] = np.cos(yaw)
        arm[:, 5] = d.qpos[ids.finger_qadr].sum(1) / (2 * FINGER_OPEN)
        arm[:, 6:13] = d.qpos[ids.arm_qadr]
        q = d.xquat[self._obj_bid]
        q *= np.where(q[:, :1] >= 0, 1.0, -1.0)
        out[26:29], out[29:33], out[33] = d.xpos[self._obj_bid[0]], q[0], d.qpos[ids.lid_qadr]
        out[34:37], out[37:41] = d.xpos[self._obj_bid[1]], q[1]
        out[41:44], out[44:48] = d.xpos[self._obj_bid[2]], q[2]
        return out.astype(np.float32)

    def _obs(self):
        s = self._state_vector()
        if self.obs_mode == "state":
            return s
        if self.obs_mode == "relative":
            return np.concatenate([s, relative_features(s)])
        S = self.image_size
        return {"state": s[:PROPRIO_DIM], "front": self.render_camera("front", S, S, shadows=False),
                "wrist_left": self.render_camera("left_wrist", S, S, shadows=False),
                "wrist_right": self.render_camera("right_wrist", S, S, shadows=False)}

    def render_camera(self, camera: str, height: int, width: int,
                      shadows: bool = True) -> np.ndarray:
        """RGB uint8 (height, width, 3) from a named camera: front, top, left_wrist, right_wrist."""
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, width)
        r = self._renderers[key]
        r.update_scene(self.data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows
        return r.render().copy()

    def render(self, camera: str = "front") -> np.ndarray:
        """RGB uint8 (H, W, 3) frame of `camera` at render_size, for videos: Gymnasium's "rgb_array"
        frame. Returned for render_mode=None too (the module docstring says why)."""
        return self.render_camera(camera, *self.render_size)

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers = {}


# --------------------------------------------------------------------------------------------------
# Gymnasium registration (idempotent: a second import or importlib.reload() registers nothing new)
# --------------------------------------------------------------------------------------------------
for _id, _task in ENV_IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(_id, entry_point=f"{__name__}:AirPodsEnv", kwargs={"task": _task})
