"""A Gymnasium environment for one Vision Agent's problem (SPEC sections 1-3).

The agent sees the robot and the target in its omnidirectional 640x480 image only, as the discrete
state s = (D, Z_R, Z_T, Theta, Phi) of ``agent.state``, and commands one of the 15 (v, w) pairs.
The dynamics, termination and reward are the compiled kernel's own functions (``agent.kernel``:
``sample_start``, ``env_step``, ``observe``): an episode here is transition for transition the
episode the trainer runs for the same start, action sequence and kernel random stream.

Registered on ``import agent.gym_env`` as ``"odvs/VisionAgent-v0"`` (``ENV_ID``)::

    import gymnasium
    import agent.gym_env
    env = gymnasium.make("odvs/VisionAgent-v0", height_m=2.4)

or, without the import, ``gymnasium.make("agent.gym_env:odvs/VisionAgent-v0")``.

The step limit (``cfg.reward.max_steps``, 200 in SPEC) is applied by the environment itself, as a
truncation (SPEC: the timeout is not a terminal state); it is registered with
``max_episode_steps=None`` so that ``gymnasium.make`` adds no ``TimeLimit`` on top. Passing
``max_episode_steps=N`` to ``make`` adds one anyway; it truncates at min(N, max_steps).
"""
from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from . import kernel as K
from .config import LearningConfig, preset as _preset

__all__ = ["VisionAgentEnv"]

_CAMERA_KEYS = ("height_m", "xi", "g_px", "mirrored")
_ROBOT_KEYS = ("linear_gain", "angular_gain", "noise")


class VisionAgentEnv(gymnasium.Env):
    """One Vision Agent driving the sensorless robot to a target in its image.

    **Observation** (``Discrete(n_states + 1)``, 7681 with SPEC's classes): the state index
    ``(((D * 5 + Z_R) * 4 + Z_T) * 8 + Theta) * 6 + Phi`` of ``agent.state.StateConfig`` (a Q-table
    row). Indices ``< per_d`` (960) are the terminal goal layer D0 (the robot reached the target);
    the extra index ``lost_index`` (= ``n_states`` = 7680) is the observation after the robot left
    the view or hit the tripod, and has no Q-table row.

    **Action** (``Discrete(15)``): ``a = 5 * i_v + i_w``, v = (0.08, 0.20, 0.50)[i_v] m/s and
    w = (-60, -30, 0, +30, +60)[i_w] deg/s, held for one 0.5 s control step (scaled by the robot's
    gains, with actuation noise if switched on).

    **Start** (``reset``): by default a start as the learner's free starts draw it (target uniform
    over the image area of Z2..Z5, robot uniform over the ring with d > 4 px, heading uniform in the
    image; SPEC section 3's test starts draw the heading uniform on the floor instead, see
    ``agent.train.evaluate``), or a fixed configuration given in image coordinates through ``options``.

    **Reward**: +10 on reaching the target (d <= 4 px), -60 on leaving the view (r >= 240 px) or on
    hitting the tripod (the step's arc enters the blind disc r <= 10 px), else the shaping term
    0.25 (rho_v + rho_th) of SPEC section 3. There is no extra reward on timeout.

    Args:
        preset: name of an ``agent.config`` preset (ignored when ``config`` is given).
        config: a full ``LearningConfig``; overrides ``preset``.
        height_m, xi, g_px, mirrored: camera overrides (``None`` keeps the config's value).
        linear_gain, angular_gain, noise: robot overrides (``None`` keeps the config's value).
        render_mode: ``None`` or ``"rgb_array"`` (a (480, 640, 3) uint8 RGB frame).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        preset: str = "paper",
        config: LearningConfig | None = None,
        *,
        height_m: float | None = None,
        xi: float | None = None,
        g_px: float | None = None,
        mirrored: bool | None = None,
        linear_gain: float | None = None,
        angular_gain: float | None = None,
        noise: bool | None = None,
        render_mode: str | None = None,
    ) -> None:
        cfg = config if config is not None else _preset(preset)
        if not isinstance(cfg, LearningConfig):
            raise TypeError(f"config must be a LearningConfig, got {type(cfg).__name__}")
        given = dict(height_m=height_m, xi=xi, g_px=g_px, mirrored=mirrored,
                     linear_gain=linear_gain, angular_gain=angular_gain, noise=noise)
        cam_kw = {k: given[k] for k in _CAMERA_KEYS if given[k] is not None}
        rob_kw = {k: given[k] for k in _ROBOT_KEYS if given[k] is not None}
        if cam_kw:
            cfg = cfg.with_camera(**cam_kw)
        if rob_kw:
            cfg = cfg.with_robot(**rob_kw)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")

        self.config: LearningConfig = cfg
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(cfg.state.n_states + 1)
        self.action_space = spaces.Discrete(cfg.actions.n)
        self._P = K.env_params(cfg)
        self._krng = K.new_rng(0)  # replaced at every reset
        self._pose = np.zeros(3)  # floor pose (x m, y m, psi rad): simulator truth, unseen by the agent
        self._target = (0.0, 0.0)  # image position of the target (px)
        self._obs = cfg.state.lost_index
        self._steps = 0
        self._outcome = K.RUNNING
        self._needs_reset = True
        self._started = False

    # --- pickling: the kernel parameters are derived data, rebuilt from the config -------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_P", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._P = K.env_params(self.config)

    # --- read-only views ------------------------------------------------------------------------
    @property
    def floor_pose(self) -> tuple[float, float, float]:
        """The robot's floor pose (x m, y m, psi rad): simulator truth the agent never sees."""
        return float(self._pose[0]), float(self._pose[1]), float(self._pose[2])

    @property
    def target(self) -> tuple[float, float]:
        """The target's image position (u px, v px)."""
        return self._target

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    # --- the API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """Start a new episode.

        Args:
            seed: seeds ``self.np_random`` (``None``: keep the current generator, or seed from OS
                entropy on first use). Every reset draws a fresh 64-bit seed from ``self.np_random``
                for the kernel's random stream (start sampling and actuation noise), so a seeded
                reset followed by unseeded ones is a reproducible sequence of episodes.
            options: ``None`` or ``{}`` for a random start (image-uniform heading), or
                ``{"robot": (u, v, heading_rad), "target": (tu, tv)}`` for a fixed start in image
                coordinates (heading measured in the image, atan2 convention: 0 along +u, +pi/2
                along +v). The robot must lie strictly inside the ring (10 < r < 240 px), the target
                in Z2..Z5 (40 < r_T < 240 px), and the two must not already be within 4 px.

        Returns:
            observation: the start state index (never ``lost_index`` and never in the D0 layer).
            info: as in :meth:`step`, with ``outcome = "running"`` and ``steps = 0``.

        Raises:
            ValueError: unknown option keys or an invalid fixed start (the message names the problem).
            RuntimeError: no start found by rejection sampling (only for degenerate configs).
        """
        super().reset(seed=seed)
        self._krng = K.new_rng(int(self.np_random.integers(0, 2**64, dtype=np.uint64)))
        P = self._P
        if options:
            unknown = set(options) - {"robot", "target"}
            if unknown:
                raise ValueError(f"reset options: unknown keys {sorted(unknown)}; known: 'robot', 'target'")
            if "robot" not in options or "target" not in options:
                raise ValueError("reset options: a fixed start needs both 'robot': (u, v, heading) "
                                 "and 'target': (tu, tv)")
            obs = self._fixed_start(options["robot"], options["target"])
        else:
            start = np.empty(5)
            s = K.sample_start(P, self._krng, -1, -1, -1, -1, self.config.lem.max_start_tries, start)
            if s < 0:
                raise RuntimeError(f"no start found in {self.config.lem.max_start_tries} tries")
            self._pose[:] = start[:3]
            self._target = (float(start[3]), float(start[4]))
            obs = int(s)
        self._obs = obs
        self._steps = 0
        self._outcome = K.RUNNING
        self._needs_reset = False
        self._started = True
        return obs, self._info()

    def step(self, action: int) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        """Drive one control step with ``action``.

        Returns:
            observation (int): the new state index; a D0-layer index (``< per_d``) on success,
                ``lost_index`` when the robot left the view or hit the tripod.
            reward (float): the kernel's reward: +10 success, -60 failure, else
                0.25 (rho_v + rho_th) (SPEC section 3).
            terminated (bool): the episode reached a terminal state: the robot reached the target
                (d <= 4 px), left the view (r >= 240 px) or hit the tripod (its arc entered the blind
                disc). Bootstrap with 0 after a terminal step.
            truncated (bool): the step limit ``cfg.reward.max_steps`` (200) was reached without
                termination (a timeout: not a terminal state, bootstrap from the observation). Never
                true together with ``terminated``.
            info (dict): ``outcome`` one of ``"running"``, ``"success"``, ``"left_view"``,
                ``"hit_tripod"``, ``"timeout"`` (``agent.kernel.OUTCOME_NAMES``); the image
                measurements of the new pose ``u``, ``v`` (px), ``heading`` (rad, image),
                ``r_robot`` (px from the image centre), ``d`` (px to the target), ``theta`` (rad,
                heading vs robot->target), ``phi`` (rad, heading vs outward radial); ``target``
                (tu, tv) in px; ``steps`` taken in this episode. After a failure the measurements
                are those of the pose outside the ring (or beside the tripod), as the camera model
                would place it.

        Raises:
            gymnasium.error.ResetNeeded: ``step`` before ``reset`` or after the episode ended
                (terminated or truncated); call ``reset`` first.
            gymnasium.error.InvalidAction: ``action`` is not in ``action_space``.
        """
        if self._needs_reset:
            raise gymnasium.error.ResetNeeded(
                "VisionAgentEnv.step: the episode has ended (or never started); call reset() first")
        if not self.action_space.contains(action):
            raise gymnasium.error.InvalidAction(
                f"VisionAgentEnv.step: action must be an integer in [0, {self.action_space.n}), got {action!r}")
        a = int(action)
        status, reward, s = K.env_step(self._pose, a, self._target[0], self._target[1], self._P, self._krng)
        self._steps += 1
        terminated = status != K.RUNNING
        truncated = not terminated and self._steps >= self._P.max_steps
        self._outcome = K.TIMEOUT if truncated else int(status)
        self._obs = self.config.state.lost_index if s < 0 else int(s)
        self._needs_reset = terminated or truncated
        return self._obs, float(reward), bool(terminated), bool(truncated), self._info()

    def render(self) -> np.ndarray | None:
        """``rgb_array``: a (480, 640, 3) uint8 RGB frame of the camera's view: the visible ring with
        its zone edges, the blind disc, the target (its 4 px goal circle) and the robot with a heading
        arrow. ``None`` when ``render_mode`` is ``None``. Before the first reset only the ring is drawn."""
        if self.render_mode is None:
            return None
        return self._draw()

    def close(self) -> None:
        """Nothing to release (the frame is drawn on demand)."""

    # --- helpers ----------------------------------------------------------------------------------
    def _fixed_start(self, robot, target) -> int:
        P = self._P
        cam, st = self.config.camera, self.config.state
        try:
            u, v, hd = (float(x) for x in robot)
        except (TypeError, ValueError):
            raise ValueError(f"reset options: 'robot' must be (u, v, heading_rad), got {robot!r}") from None
        try:
            tu, tv = (float(x) for x in target)
        except (TypeError, ValueError):
            raise ValueError(f"reset options: 'target' must be (tu, tv), got {target!r}") from None
        if not all(math.isfinite(x) for x in (u, v, hd, tu, tv)):
            raise ValueError(f"reset options: non-finite robot {robot!r} or target {target!r}")
        r = math.hypot(u - cam.cx, v - cam.cy)
        if not cam.r_blind_px < r < cam.r_rim_px:
            raise ValueError(f"reset options: robot at image radius {r:.2f} px is outside the visible ring "
                             f"({cam.r_blind_px:g} < r < {cam.r_rim_px:g} px)")
        r_t = math.hypot(tu - cam.cx, tv - cam.cy)
        lo = st.zone_edges_px[st.first_target_zone]
        if not lo < r_t < cam.r_rim_px:
            raise ValueError(f"reset options: target at image radius {r_t:.2f} px is outside the target zones "
                             f"Z{st.first_target_zone + 1}..Z{st.n_zones} ({lo:g} < r_T < {cam.r_rim_px:g} px)")
        if math.hypot(tu - u, tv - v) <= st.d_edges_px[0]:
            raise ValueError(f"reset options: robot is already at the target "
                             f"(d = {math.hypot(tu - u, tv - v):.2f} <= {st.d_edges_px[0]:g} px)")
        x, y, psi = K.unproject(u, v, K.wrap(hd), P)
        # As in sample_start, the state is that of the forward projection (the agent's own view).
        u2, v2, hd2, r2, d2, theta2, phi2 = K.observe(x, y, psi, tu, tv, P)
        if not (cam.r_blind_px < r2 < cam.r_rim_px) or d2 <= st.d_edges_px[0]:
            raise ValueError("reset options: the start is on the edge of the ring or of the goal "
                             "after projecting to the floor and back; move it slightly inward")
        self._pose[:] = (x, y, psi)
        self._target = (tu, tv)
        return int(K.state_index(d2, r2, r_t, theta2, phi2, P))

    def _measure(self) -> tuple[float, ...]:
        return tuple(float(x) for x in K.observe(self._pose[0], self._pose[1], self._pose[2],
                                                 self._target[0], self._target[1], self._P))

    def _info(self) -> dict[str, Any]:
        u, v, hd, r, d, theta, phi = self._measure()
        return {
            "outcome": K.OUTCOME_NAMES[self._outcome],
            "u": u, "v": v, "heading": hd, "r_robot": r, "d": d, "theta": theta, "phi": phi,
            "target": (self._target[0], self._target[1]),
            "steps": self._steps,
        }

    def _draw(self) -> np.ndarray:
        import cv2

        cam, st = self.config.camera, self.config.state
        frame = np.zeros((cam.height_px, cam.width_px, 3), dtype=np.uint8)
        c = (int(round(cam.cx)), int(round(cam.cy)))
        aa = cv2.LINE_AA
        cv2.circle(frame, c, int(round(cam.r_rim_px)), (48, 48, 48), -1, aa)
        for e in st.zone_edges_px[1:-1]:
            cv2.circle(frame, c, int(round(e)), (80, 80, 80), 1, aa)
        cv2.circle(frame, c, int(round(cam.r_rim_px)), (200, 200, 200), 1, aa)
        cv2.circle(frame, c, int(round(cam.r_blind_px)), (110, 30, 30), -1, aa)  # blind disc / tripod
        if not self._started:
            return frame  # no episode yet
        tu, tv = self._target
        t = (int(round(tu)), int(round(tv)))
        cv2.circle(frame, t, max(int(round(st.d_edges_px[0])), 2), (40, 220, 40), -1, aa)
        cv2.drawMarker(frame, t, (40, 220, 40), cv2.MARKER_CROSS, 14, 1, aa)
        u, v, hd, *_ = self._measure()
        if all(math.isfinite(x) for x in (u, v, hd)) and abs(u) < 1e5 and abs(v) < 1e5:
            p = (int(round(u)), int(round(v)))
            q = (int(round(u + 18.0 * math.cos(hd))), int(round(v + 18.0 * math.sin(hd))))
            colour = (60, 140, 255) if self._outcome in (K.RUNNING, K.SUCCESS) else (255, 60, 60)
            cv2.circle(frame, p, 6, colour, -1, aa)
            cv2.arrowedLine(frame, p, q, (255, 255, 255), 2, aa, 0, 0.35)
        label = f"step {self._steps}  {K.OUTCOME_NAMES[self._outcome]}"
        cv2.putText(frame, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (230, 230, 230), 1, aa)
        return frame


ENV_ID = "odvs/VisionAgent-v0"


def register() -> None:
    """Register ``ENV_ID`` with Gymnasium (done on import; again is a no-op, without a warning)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="agent.gym_env:VisionAgentEnv", max_episode_steps=None)


register()
