"""Meta-World v3 tasks seen from the wrist camera, with their scripted experts.

Each registered task pairs a Meta-World environment with its expert policy and a
language description. `SimTask` resets to a reproducible random configuration
from an integer seed, steps with Meta-World's action ([dx, dy, dz] in [-1, 1],
1 = 1 cm of hand motion, then the gripper command: -1 open, +1 close), renders
the wrist camera and reports its 4x4 world pose in the OpenCV convention.
"""

from __future__ import annotations

import importlib
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from lmls import geometry
from lmls.envs.approach_offset import ApproachOffset
from lmls.envs.carry_expert import CarryExpert, CorrectingExpert
from lmls.envs.expert_run import run_expert
from lmls.envs.obstacle_push import ObstacleExpert, centre_the_wall
from lmls.envs.sim_camera import (
    SimCameraConfig,
    apply_camera_config,
    load_triton_before_mesa,
    make_renderer,
    render_displaced,
)
from lmls.errors import SourceError
from lmls.registry import Registry

__all__ = [
    "CAMERA_NAME",
    "METAWORLD_V3",
    "TASKS",
    "SimStep",
    "SimTask",
    "SimTaskSpec",
    "make_sim_task",
    "metaworld_policy",
    "touching_object",
]

CAMERA_NAME = "gripperPOV"
"""Meta-World's wrist camera: upright, tracking the hand with a fixed orientation."""


@dataclass(frozen=True)
class SimTaskSpec:
    """A Meta-World environment and the scripted expert that solves it."""

    env_name: str
    """Meta-World v3 environment name, e.g. "push-v3"."""
    policy: str
    """Expert policy class in `metaworld.policies`."""
    description: str
    """The task in words (stored as the dataset's task string)."""
    max_steps: int = 300
    """Environment steps before an episode is cut off (Meta-World allows 500)."""
    experts: tuple[Callable[[], Any], ...] = ()
    """Scripted experts taken in turn (episode k uses expert k mod n); empty: `policy` from metaworld.policies."""
    expert_names: tuple[str, ...] = ()
    """A name for each of `experts` (stored with every episode)."""
    prepare: Callable[[Any], None] | None = None
    """Changes to the environment's model made once, before the first reset."""
    make: Callable[[str, SimCameraConfig | None], Any] | None = None
    """A task not built on Meta-World: makes it (with SimTask's interface) from the name and camera."""
    robot: str = "sawyer"
    """The simulated arm (the dataset's robot_type)."""
    kind: str = "metaworld"
    """The simulator family, recorded as the dataset's source kind."""
    revision: int = 0
    """Bumped when the experts change what they demonstrate (lmls bench names its datasets by it)."""
    phase: Callable[[np.ndarray], str] | None = None
    """The task's phase at a state (`lmls.evaluation.agreement.PHASES`) from its (39,) observation, where
    Meta-World's near_object and grasp_success flags do not tell it; None: read the flags."""
    independent_goals: bool = True
    """Whether `lmls eval --goal independent` can make its goals with a noisy run of the expert (else it falls
    back to `perturbed`)."""


TASKS: Registry[SimTaskSpec] = Registry("task")
TASKS.add("push", SimTaskSpec("push-v3", "SawyerPushV3Policy", "push the puck to the goal"))
TASKS.add(
    "push-carry",
    SimTaskSpec(
        "push-v3",
        "lmls.envs.carry_expert.CarryExpert",
        "push the puck to the goal (the expert grips it, holds still, then carries it)",
        experts=(CarryExpert,),
        expert_names=("carry",),
    ),
)
TASKS.add(
    "push-correct",
    SimTaskSpec(
        "push-v3",
        "lmls.envs.carry_expert.CorrectingExpert",
        "push the puck to the goal (the expert approaches up to 1.5 cm off, slides onto the puck, grips, carries)",
        experts=(CorrectingExpert,),
        expert_names=("correct",),
    ),
)
TASKS.add(
    "pick-place", SimTaskSpec("pick-place-v3", "SawyerPickPlaceV3Policy", "pick up the puck and place it at the goal")
)
TASKS.add("door-open", SimTaskSpec("door-open-v3", "SawyerDoorOpenV3Policy", "open the door"))
DIAL_PUSH_OFFSET = np.array([0.05, 0.02, 0.09])
"""Where dial-turn's expert puts the hand to push the dial round, from the dial's rim point (metres)."""


def dial_turn_phase(state: np.ndarray) -> str:
    """Dial-turn's phase as its expert's: turning once the hand is within 2 cm of the dial's push point across
    and in height, where the expert starts to push; the approach before. Its grasp_success flag is always 1, and
    near_object (1 cm of the push point) is true only in passing, as the pushing hand leads that point."""
    hand, push = state[:3], state[4:7] + DIAL_PUSH_OFFSET
    near = np.linalg.norm(hand[:2] - push[:2]) <= 0.02 and abs(hand[2] - push[2]) <= 0.02
    return "carry or turn" if near else "approach"


TASKS.add("dial-turn", SimTaskSpec("dial-turn-v3", "SawyerDialTurnV3Policy", "turn the dial", phase=dial_turn_phase))
TASKS.add(
    "obstacle-push",
    SimTaskSpec(
        "push-wall-v3",
        "lmls.envs.obstacle_push.ObstacleExpert",
        "push the puck around the wall to the goal",
        max_steps=400,
        experts=(partial(ObstacleExpert, -1), partial(ObstacleExpert, 1)),
        expert_names=("left", "right"),
        prepare=centre_the_wall,
        revision=1,  # 1: both experts put the puck down on the goal and rise to the same view above it
    ),
)


def _make_knob(name: str, camera: SimCameraConfig | None) -> Any:
    from lmls.envs.panda_knob import KnobTask

    return KnobTask(name, camera)


TASKS.add(
    "knob",
    SimTaskSpec(
        "panda-knob",
        "lmls.envs.panda_knob.KnobExpert",
        "turn the knob to the goal angle",
        max_steps=60,
        make=_make_knob,
        robot="panda",
        kind="panda",
    ),
)


METAWORLD_V3 = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-close-v3",
    "faucet-open-v3",
    "hammer-v3",
    "hand-insert-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "pick-place-wall-v3",
    "plate-slide-back-side-v3",
    "plate-slide-back-v3",
    "plate-slide-side-v3",
    "plate-slide-v3",
    "push-back-v3",
    "push-v3",
    "push-wall-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "soccer-v3",
    "stick-pull-v3",
    "stick-push-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-close-v3",
    "window-open-v3",
)
"""Every environment Meta-World 3.1.1 registers (its `ALL_V3_ENVIRONMENTS`; a test holds the two equal). Each
is an lmls task as metaworld:NAME with Meta-World's own scripted expert, e.g. `lmls collect --task
metaworld:drawer-open-v3`.

lmls builds these environments from `metaworld.MT1` rather than through Meta-World's gymnasium registration
(`gym.make("Meta-World/MT1", env_name=...)`): the registered environment's wrappers set one of MT1's 50
pre-drawn configurations at every reset, where lmls draws each start from its own seed (so that collection, val
and test starts never coincide), and lmls needs the MuJoCo model itself to aim, tilt and render the wrist camera
and to snapshot and restore states."""

_POLICIES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}
"""Environments whose expert's class name does not follow Meta-World's Sawyer<Name>V3Policy pattern."""


def metaworld_policy(env_name: str) -> str:
    """The class in `metaworld.policies` of the scripted expert of Meta-World environment `env_name`."""
    words = env_name.removesuffix("-v3").split("-")
    return _POLICIES.get(env_name, "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy")


for _env in METAWORLD_V3:
    TASKS.add(
        f"metaworld:{_env}",
        SimTaskSpec(
            _env,
            metaworld_policy(_env),
            f"{_env.removesuffix('-v3').replace('-', ' ')} (Meta-World's {_env})",
            max_steps=500,  # Meta-World's own episode limit
        ),
    )


@dataclass
class SimStep:
    """What one environment step (or reset) returns."""

    image: np.ndarray
    """(H, W, 3) uint8 RGB from the wrist camera."""
    camera_pose: np.ndarray
    """(4, 4) transform_camera_to_world, OpenCV convention (x right, y down, z forward)."""
    state: np.ndarray
    """(39,) Meta-World observation: hand xyz, gripper opening, object poses, goal xyz."""
    reward: float
    """Meta-World's dense reward for the step (0 after a reset)."""
    success: bool
    """Whether the task is solved in this state."""
    info: dict
    """Meta-World's info dict (near_object, grasp_success, obj_to_target, ...)."""
    success_any: bool = False
    """Whether any simulator step since the previous observation solved the task (a servo move runs several);
    `success` is whether this state solves it."""


def touching_object(data, pads: tuple[int, int], object_geom_id: int) -> bool:
    """Meta-World's `touching_object` (both finger pads push on the object), read from MuJoCo's contact arrays
    instead of a Python loop over contacts (a fifth of an evaluation step's time). Each pad's forces are summed
    in contact order, as Meta-World sums them, so the answer is the same bit for bit."""
    contact = data.contact
    geoms, rows = contact.geom, contact.efc_address
    on_object = (geoms == object_geom_id).any(axis=1)

    def force(pad: int) -> float:
        return sum(float(data.efc_force[row]) for row in rows[on_object & (geoms == pad).any(axis=1)])

    return force(pads[0]) > 0 and force(pads[1]) > 0


class SimTask:
    """One Meta-World environment rendered from the wrist camera."""

    def __init__(self, name: str, camera: SimCameraConfig | None = None) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        load_triton_before_mesa()
        self.name = name
        self.spec = TASKS.get(name)
        self.camera = camera or SimCameraConfig()
        try:
            import metaworld
            import mujoco

            policies = importlib.import_module("metaworld.policies")
        except ImportError as err:
            raise SourceError(f"the simulator needs metaworld and mujoco ({err}); run `make venv`") from None
        self._mujoco = mujoco
        benchmark = metaworld.MT1(self.spec.env_name, seed=0)  # MT1: the goal is visible to the expert
        self.env = benchmark.train_classes[self.spec.env_name]()
        self.env.set_task(benchmark.train_tasks[0])
        self.env.max_path_length = 10**6  # lmls's loops bound episodes (collect, eval); never Meta-World's truncation
        self.experts = [make() for make in self.spec.experts] or [getattr(policies, self.spec.policy)()]
        self.expert = self.experts[0]
        self.expert_name = self.spec.expert_names[0] if self.spec.expert_names else self.spec.policy
        if self.spec.prepare is not None:
            self.spec.prepare(self.env)
        try:
            pads = (self.env.data.geom("leftpad_geom").id, self.env.data.geom("rightpad_geom").id)
        except KeyError:  # not a Sawyer scene with finger pads: Meta-World's own test stays
            pass
        else:
            self.env.touching_object = partial(touching_object, self.env.data, pads)
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high", category=UserWarning)
        model = self.env.model
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        apply_camera_config(model, self.camera_id, self.camera)
        self._renderer = make_renderer(
            model, self.camera.image_size, self.camera.image_size, reflections=self.camera.shadows
        )
        self._state = np.zeros(39)

    @property
    def fps(self) -> int:
        """Control rate of the environment, steps per second (Meta-World: 80)."""
        return round(1.0 / self.env.dt)

    def reset(self, seed: int) -> SimStep:
        """Resets to the random object/goal configuration drawn from `seed`."""
        # Meta-World draws the configuration from its own seeded generator, re-drawing
        # configurations it rejects (e.g. puck too close to the goal).
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.seed(int(seed) % 2**32)
        state, info = self.env.reset()
        # Meta-World moves the goal's site after its last forward pass, so the first image would show the marker
        # where the previous episode had it. Positions only (no forward pass: the solver's warm start, and so the
        # physics, stay exactly what they were).
        self._mujoco.mj_kinematics(self.env.model, self.env.data)
        self._mujoco.mj_camlight(self.env.model, self.env.data)
        self._state = state
        reset_expert = getattr(self.expert, "reset", None)  # lmls experts may draw per-episode choices
        if reset_expert is not None:
            reset_expert(seed)
        return self._observe(0.0, False, info)

    def step(self, action: np.ndarray, render: bool = True) -> SimStep:
        """Applies a Meta-World action [dx, dy, dz, grip] (clipped to [-1, 1]); `render=False` skips the image."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        state, reward, _, _, info = self.env.step(action)
        self._state = state
        return self._observe(float(reward), bool(info.get("success", 0.0)), info, render)

    def command_for_motion(self, motion_camera: np.ndarray, gripper_close: bool | None) -> np.ndarray:
        """The Meta-World action that moves the wrist camera by `motion_camera`.

        The motion is a relative camera transform (camera frame, OpenCV). The camera
        rides on the hand with a fixed orientation, so the hand moves by the camera's
        world displacement P_t T_c - P_t; Meta-World's Sawyer does not rotate its
        hand, so the rotation part is not executable here and is dropped. One action
        unit is `env.action_scale` metres (1 cm). The gripper opens unless told to close.
        """
        pose = self.camera_pose()
        displacement = geometry.compose(pose, motion_camera)[:3, 3] - pose[:3, 3]
        xyz = np.clip(displacement / self.env.action_scale, -1.0, 1.0)
        return np.concatenate([xyz, [1.0 if gripper_close else -1.0]])

    def snapshot(self) -> tuple:
        """Everything a step changes (MuJoCo's integration state and Meta-World's own), for `restore`."""
        mujoco, model, data = self._mujoco, self.env.model, self.env.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, physics, spec)
        env = self.env
        last = None if env._last_stable_obs is None else env._last_stable_obs.copy()
        python = (env.curr_path_length, env._prev_obs.copy(), last, env._did_see_sim_exception)
        return physics, python, self._state.copy()

    def restore(self, snapshot: tuple) -> None:
        """Puts the simulation back where `snapshot` was taken: the steps that follow are the ones that would have
        followed it, to within floating-point rounding (MuJoCo recomputes the derived quantities)."""
        mujoco, model, data = self._mujoco, self.env.model, self.env.data
        physics, python, state = snapshot
        mujoco.mj_setState(model, data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
        env = self.env
        env.curr_path_length, prev, last, env._did_see_sim_exception = python
        env._prev_obs, env._last_stable_obs = prev.copy(), None if last is None else last.copy()
        self._state = state.copy()

    def move_camera(
        self,
        motion_camera: np.ndarray,
        gripper_close: bool | None,
        substeps: int = 5,
        tolerance: float = 0.002,
        render: bool = True,
    ) -> tuple[SimStep, int]:
        """Drives the wrist camera to `pose @ motion_camera`, as a robot's position controller would.

        Meta-World's hand follows a mocap target with a lag (a 1 cm command moves it
        about 0.5 cm in that step and the rest over the next few), so one command per
        action executes only part of it. Here the mocap target is set to where the hand
        must be for the camera to reach its target, and the simulation runs until the
        camera is within `tolerance` metres of it or `substeps` steps pass; the image
        is rendered once, at the end (not at all with `render=False`). Returns (the last step, the steps
        simulated). Rotation is dropped, as in `command_for_motion`.
        """
        pose = self.camera_pose()
        target = geometry.compose(pose, motion_camera)[:3, 3]
        data = self.env.data
        hand_target = target - (pose[:3, 3] - data.body("hand").xpos)  # the camera rides rigidly on the hand
        grip = 1.0 if gripper_close else -1.0
        step, count, solved = None, 0, False
        for count in range(1, substeps + 1):  # noqa: B007 - count is the number of steps afterwards
            delta = np.clip((hand_target - data.mocap_pos[0]) / self.env.action_scale, -1.0, 1.0)
            step = self.step(np.concatenate([delta, [grip]]), render=False)
            solved = solved or step.success
            if np.linalg.norm(target - step.camera_pose[:3, 3]) < tolerance:
                break
        assert step is not None
        return replace(step, image=self.render() if render else step.image, success_any=solved), count

    def actuate_gripper(self, close: bool, steps: int) -> tuple[SimStep, int]:
        """Opens or closes the gripper over `steps` simulator steps, the hand's target held where it is."""
        command = np.array([0.0, 0.0, 0.0, 1.0 if close else -1.0])
        step, solved = None, False
        for _ in range(steps):
            step = self.step(command, render=False)
            solved = solved or step.success
        assert step is not None
        return replace(step, image=self.render(), success_any=solved), steps

    def expert_goal(
        self,
        seed: int,
        max_steps: int,
        settle_steps: int = 5,
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, bool]:
        """(goal image, solved): runs the expert from the configuration of `seed` without
        rendering until the task is solved (and the expert finished), then `settle_steps` more,
        and renders the final view. With `noise`, Gaussian noise of that std (Meta-World units,
        1 = 1 cm) drawn from `rng` is added to each xyz command, as in `collect --action-noise`."""
        solved = run_expert(self, seed, max_steps, settle_steps, noise, rng)
        return self.render(), solved

    def select_expert(self, k: int) -> str:
        """Uses expert k mod n from now on (tasks with several experts, e.g. left and right); returns its name."""
        self.expert = self.experts[k % len(self.experts)]
        if self.spec.expert_names:
            self.expert_name = self.spec.expert_names[k % len(self.experts)]
        return self.expert_name

    def offset_approach(self, radius: float) -> None:
        """Makes every expert of the task demonstrate a correction (`ApproachOffset`): its approach aimed up to
        `radius` metres beside the object, then its recovery onto it."""
        self.experts = [ApproachOffset(expert, radius) for expert in self.experts]
        self.expert = self.experts[0]

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action [dx, dy, dz, grip] for the current state."""
        return np.clip(self.expert.get_action(self._state), -1.0, 1.0)

    @property
    def expert_unit_m(self) -> float:
        """Metres of world-frame hand translation per unit of an expert action's first three entries."""
        return float(self.env.action_scale)

    def camera_pose(self) -> np.ndarray:
        """(4, 4) world pose of the wrist camera, OpenCV convention."""
        data = self.env.data
        pose_gl = geometry.make_transform(data.cam_xmat[self.camera_id].reshape(3, 3), data.cam_xpos[self.camera_id])
        return geometry.opengl_to_opencv_camera(pose_gl)

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB image from the wrist camera, the right way up."""
        self._renderer.update_scene(self.env.data, camera=self.camera_id)
        return self._renderer.render().copy()

    def render_displaced(self, offset: np.ndarray) -> np.ndarray:
        """The wrist camera's image from its pose moved by `offset` ((4, 4), camera frame), the scene unchanged."""
        return render_displaced(self._renderer, self.env.data, self.camera_id, offset)

    def _observe(self, reward: float, success: bool, info: dict, render: bool = True) -> SimStep:
        image = self.render() if render else np.zeros((0, 0, 3), np.uint8)
        return SimStep(image, self.camera_pose(), self._state.copy(), reward, success, dict(info), success)

    def close(self) -> None:
        self._renderer.close()
        self.env.close()

    def __enter__(self) -> SimTask:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_sim_task(name: str, camera: SimCameraConfig | None = None) -> SimTask:
    """The registered simulated task `name` (raises UnknownNameError listing the tasks): a Meta-World
    `SimTask`, or the task's own class with the same interface (e.g. the Panda's knob)."""
    spec = TASKS.get(name)
    return spec.make(name, camera) if spec.make is not None else SimTask(name, camera)
