"""Batched kinematics of a dVRK PSM: forward kinematics, Jacobian, inverse kinematics, limits.

The model is the packaged URDF (`robots/psm.urdf`) loaded as a pytorch-kinematics serial chain
from the RCM to the tool tip, evaluated in float64 for many arms at once (`backend="urdf"`);
`backend="dh"` evaluates the same kinematics by the direct modified-DH product of `robots.dh`,
about twice as fast on CPU (tests check the two agree). The outer yaw and pitch rotate about
axes through the remote centre of motion (RCM) and the insertion slides along the shaft, so the
shaft line passes through the RCM for every joint value: the RCM holds by construction.

Frames: "rcm" is the DH base frame (at q = 0 the shaft points along -z); "world" is the scene
frame, related by `base_pose` (world_T_rcm, the port placement; identity by default). Every
method takes `frame="world"` (the default) or `frame="rcm"`; without a base pose they agree.

Joint order is the dVRK's: outer yaw, outer pitch, insertion (m), instrument roll, wrist pitch,
wrist yaw. NumPy inputs give NumPy outputs (of `dtype`); tensors give tensors on `device`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch

from robots.dh import JAW_LIMITS, JAW_SPEED, PRISMATIC, PSM_DH, TOOL_TIP_LENGTH, dh_frames
from robots.ik import IKResult, closed_form_seed, solve_dls
from robots.psm_urdf import BASE_LINK, LINK_NAMES, TOOL_TIP_LINK, psm_urdf_path
from robots.se3 import axis_angle_matrix, check_rigid, rotvec

NUM_JOINTS = 6
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in PSM_DH)
BACKENDS = ("urdf", "dh")
FRAMES = ("world", "rcm")
_F64 = torch.float64


@dataclass(frozen=True)
class VelocityLimits:
    """Speed limits that bound one control step.

    Attributes:
        joint: per-joint maxima (rad/s; insertion m/s). Defaults: the dVRK PSM joint-trajectory
            maxima (pi, pi, 0.2, 6 pi, 6 pi, 6 pi), also written in the URDF.
        jaw: jaw opening speed (rad/s), 6 pi.
        linear: tool-tip translation speed (m/s). 50 mm/s is a project choice for slow,
            quasi-static retraction, not a dVRK number.
        angular: tool-tip rotation speed (rad/s), 1 rad/s; a project choice.
    """

    joint: tuple[float, ...] = tuple(j.velocity for j in PSM_DH)
    jaw: float = JAW_SPEED
    linear: float = 0.05
    angular: float = 1.0

    def __post_init__(self) -> None:
        values = (*self.joint, self.jaw, self.linear, self.angular)
        if len(self.joint) != NUM_JOINTS or not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(
                f"VelocityLimits: expected {NUM_JOINTS} positive joint speeds and positive jaw, "
                f"linear and angular speeds, got {self}"
            )


def base_pose_from_port(rcm, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_rcm (4, 4) float32 for a port at `rcm` whose zero-joint shaft points at `target`.

    The RCM frame's -z (the shaft at q = 0) points from the port to the target and its x axis
    is perpendicular to `up`. The outer yaw turns about the RCM frame's -y axis and the outer
    pitch, at q = 0, about its -x axis.
    """
    rcm = _finite_vector(rcm, "rcm")
    target = _finite_vector(target, "target")
    up = _finite_vector(up, "up")
    shaft = target - rcm
    if np.linalg.norm(shaft) < 1e-9:
        raise ValueError("target: must differ from rcm")
    z = -shaft / np.linalg.norm(shaft)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9 * np.linalg.norm(up):
        raise ValueError("up: must be non-zero and not parallel to target - rcm")
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack((x, np.cross(z, x), z), axis=1)
    pose[:3, 3] = rcm
    return pose.astype(np.float32)


def tool_points(frames, jaw_angle: float = 0.0) -> list[np.ndarray]:
    """RCM, wrist and the two jaw tips (each (3,), base frame of `frames`) of one arm.

    `frames` are the (8, 4, 4) link poses of `PSM.link_poses` for one configuration; the jaws
    open symmetrically by `jaw_angle` (rad) about the tool's z axis in its y-z plane. These four
    points are all the ray caster needs to draw the instrument's shaft and jaws.
    """
    f = np.asarray(frames, dtype=np.float64)
    if f.shape != (8, 4, 4):
        raise ValueError(f"frames: expected (8, 4, 4) link poses of one arm, got {f.shape}")
    rcm, wrist, yaw, tip = f[0, :3, 3], f[4, :3, 3], f[6, :3, 3], f[7]
    half = 0.5 * float(jaw_angle)
    along, across = tip[:3, 2], tip[:3, 1]
    jaws = [
        yaw + TOOL_TIP_LENGTH * (math.cos(half) * along + s * math.sin(half) * across)
        for s in (1.0, -1.0)
    ]
    return [rcm.copy(), wrist.copy(), *jaws]


def _finite_vector(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name}: expected 3 finite numbers, got {v!r}")
    return a


_PRISMATIC_MASK = tuple(j.joint_type == PRISMATIC for j in PSM_DH)


def _jacobian_from_frames(frames: torch.Tensor, prismatic: torch.Tensor) -> torch.Tensor:
    """Geometric tool-tip Jacobian (B, 6, 6) from frames (B, 8, 4, 4): joint i acts about or
    along z of frame i (Craig convention); `prismatic` (6,) bool marks sliding joints."""
    z = frames[:, 1:7, :3, 2]
    p = frames[:, 1:7, :3, 3]
    tip = frames[:, 7:8, :3, 3]
    lin = torch.where(prismatic[None, :, None], z, torch.cross(z, tip - p, dim=-1))
    ang = torch.where(prismatic[None, :, None], torch.zeros_like(z), z)
    return torch.cat((lin, ang), dim=-1).transpose(1, 2)


class PSM:
    """Kinematic dVRK Patient Side Manipulator with a Large Needle Driver, batched in torch.

    Args:
        base_pose: world_T_rcm (4, 4), where the port (RCM) sits in the scene; identity if None.
            `base_pose_from_port` builds one from a port position and a workspace point.
        device: "cpu" or "cuda", where tensors and the chain live.
        dtype: torch.float32 or torch.float64 for returned values; computation is float64.
        velocity_limits: speed limits for `limit_joint_step` and `limit_cartesian_step`.
        backend: "urdf" (pytorch-kinematics chain of the packaged URDF) or "dh" (direct DH).
    """

    def __init__(
        self,
        base_pose=None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        velocity_limits: VelocityLimits | None = None,
        backend: str = "urdf",
    ) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        self.device = torch.device(device)
        self.dtype = dtype
        self.backend = backend
        self.velocity_limits = velocity_limits or VelocityLimits()
        chain = pk.build_serial_chain_from_urdf(psm_urdf_path().read_text(), TOOL_TIP_LINK)
        self.chain = chain.to(dtype=_F64, device=self.device)
        names = tuple(self.chain.get_joint_parameter_names())
        if names != JOINT_NAMES:
            raise RuntimeError(f"URDF chain joints {names} differ from the DH table {JOINT_NAMES}")
        lo, hi = self.chain.get_joint_limits()
        self._lower = torch.tensor(lo, dtype=_F64, device=self.device)
        self._upper = torch.tensor(hi, dtype=_F64, device=self.device)
        self._vmax = torch.tensor(self.velocity_limits.joint, dtype=_F64, device=self.device)
        self._prismatic = torch.tensor(_PRISMATIC_MASK, device=self.device)
        self._frame_idx = torch.tensor(
            [self.chain.frame_to_idx[n] for n in (BASE_LINK, *LINK_NAMES, TOOL_TIP_LINK)],
            device=self.device,
        )
        if base_pose is None:
            base = torch.eye(4, dtype=_F64, device=self.device)
        else:
            base = self._tensor(base_pose, "base_pose")
            if base.shape != (4, 4):
                raise ValueError(f"base_pose: expected shape (4, 4), got {tuple(base.shape)}")
            check_rigid(base[None], "base_pose")
        self._base = base
        self._base_inv = torch.linalg.inv(base)

    # ----------------------------------------------------------------- properties
    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) joint limits from the URDF, (6,) float64 each (rad; insertion m)."""
        return self._lower.cpu().numpy(), self._upper.cpu().numpy()

    @property
    def jaw_limits(self) -> tuple[float, float]:
        """Jaw opening range (rad); the jaw does not move the tool-tip frame."""
        return JAW_LIMITS

    @property
    def base_pose(self) -> np.ndarray:
        """world_T_rcm (4, 4) float64."""
        return self._base.cpu().numpy()

    @property
    def rcm_position(self) -> np.ndarray:
        """The remote centre of motion in the world frame, (3,) float64."""
        return self._base[:3, 3].cpu().numpy()

    # ----------------------------------------------------------------- conversions
    def _tensor(self, x, name: str) -> torch.Tensor:
        if torch.is_tensor(x):
            t = x.detach().to(device=self.device, dtype=_F64)
        else:
            try:
                t = torch.as_tensor(np.asarray(x, dtype=np.float64), device=self.device)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name}: expected a numeric array, got {x!r:.80}") from exc
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or infinite values")
        return t

    def _joints(self, q, name: str = "q") -> torch.Tensor:
        t = self._tensor(q, name)
        if t.ndim != 2 or t.shape[1] != NUM_JOINTS or t.shape[0] == 0:
            raise ValueError(
                f"{name}: expected shape (B, {NUM_JOINTS}) with B >= 1, got {tuple(t.shape)}"
            )
        return t

    def _out(self, t: torch.Tensor, as_numpy: bool):
        if t.is_floating_point():
            t = t.to(self.dtype)
        return t.cpu().numpy() if as_numpy else t

    @staticmethod
    def _check_frame(frame: str) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame: expected one of {FRAMES}, got {frame!r}")

    def _to_frame(self, t_rcm: torch.Tensor, frame: str) -> torch.Tensor:
        return self._base @ t_rcm if frame == "world" else t_rcm

    # ----------------------------------------------------------------- kinematics (RCM frame)
    def _frames(self, q: torch.Tensor) -> torch.Tensor:
        """(B, 8, 4, 4) float64 in the RCM frame: RCM, DH frames 1-6, tool tip."""
        if self.backend == "dh":
            return dh_frames(q)
        return self.chain.forward_kinematics_tensor(q)[self._frame_idx].transpose(0, 1)

    def _kinematics(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tool-tip Jacobian (B, 6, 6) and pose (B, 4, 4), RCM frame."""
        if self.backend == "dh":
            frames = dh_frames(q)
            return _jacobian_from_frames(frames, self._prismatic), frames[:, -1]
        return self.chain.jacobian_tensor(q, ret_eef_pose=True)

    # ----------------------------------------------------------------- public kinematics
    def clamp(self, q):
        """q (B, 6) projected into the joint limits."""
        t = self._joints(q)
        return self._out(torch.clamp(t, self._lower, self._upper), not torch.is_tensor(q))

    def within_limits(self, q, tol: float = 1e-9):
        """(B,) bool: True where every joint of q (B, 6) is within its limits (+- tol)."""
        t = self._joints(q)
        ok = ((t >= self._lower - tol) & (t <= self._upper + tol)).all(dim=1)
        return self._out(ok, not torch.is_tensor(q))

    def forward_kinematics(self, q, frame: str = "world"):
        """Tool-tip pose (B, 4, 4) for joint values q (B, 6), in `frame` ("world" or "rcm").

        The tip frame's z points along the closed jaws, away from the wrist (dVRK convention).
        """
        self._check_frame(frame)
        t = self._joints(q)
        return self._out(self._to_frame(self._frames(t)[:, -1], frame), not torch.is_tensor(q))

    def link_poses(self, q, frame: str = "world"):
        """All frames (B, 8, 4, 4): RCM, DH frames 1-6 (= URDF links 1-6), tool tip."""
        self._check_frame(frame)
        t = self._joints(q)
        return self._out(self._to_frame(self._frames(t), frame), not torch.is_tensor(q))

    def shaft_axis(self, q, frame: str = "world"):
        """(wrist point (B, 3), unit shaft direction (B, 3)) of the instrument shaft line.

        The wrist point is where the wrist-pitch axis crosses the shaft; the direction points
        from the RCM side toward the tip. This line passes through the RCM for every q.
        """
        self._check_frame(frame)
        f4 = self._to_frame(self._frames(self._joints(q))[:, 4], frame)
        as_np = not torch.is_tensor(q)
        return self._out(f4[:, :3, 3], as_np), self._out(f4[:, :3, 2], as_np)

    def jacobian(self, q, frame: str = "world"):
        """Geometric tool-tip Jacobian (B, 6, 6) in `frame`: rows are the linear (m/s) then the
        angular (rad/s) velocity of the tip frame per unit joint speed."""
        self._check_frame(frame)
        jac, _ = self._kinematics(self._joints(q))
        if frame == "world":
            r = self._base[:3, :3]
            jac = torch.cat((r @ jac[:, :3], r @ jac[:, 3:]), dim=1)
        return self._out(jac, not torch.is_tensor(q))

    # ----------------------------------------------------------------- inverse kinematics
    def _targets(self, target, frame: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Target positions (B, 3) and rotations (B, 3, 3) or None, in the RCM frame."""
        t = self._tensor(target, "target")
        if t.ndim == 2 and t.shape[1] == 3 and t.shape[0] > 0:
            if frame == "world":
                t = t @ self._base_inv[:3, :3].T + self._base_inv[:3, 3]
            return t, None
        if t.ndim == 3 and t.shape[1:] == (4, 4) and t.shape[0] > 0:
            check_rigid(t, "target")
            if frame == "world":
                t = self._base_inv @ t
            return t[:, :3, 3], t[:, :3, :3]
        raise ValueError(
            f"target: expected positions (B, 3) or poses (B, 4, 4) with B >= 1, got "
            f"{tuple(t.shape)}"
        )

    def inverse_kinematics(
        self,
        target,
        q0=None,
        frame: str = "world",
        max_iterations: int = 100,
        position_tolerance: float = 1e-5,
        orientation_tolerance: float = 1e-4,
        orientation_weight: float = 0.05,
        restarts: int = 4,
        seed: int = 0,
    ) -> IKResult:
        """Joint values that put the tool tip on `target`, within the joint limits, for B arms.

        Batched damped least squares (see `robots.ik.solve_dls`). Each arm starts from q0
        (clamped into the limits) and, where that fails, again from the closed-form guess of
        `robots.ik.closed_form_seed` (already exact for pose targets whose solution is within
        the limits), then from up to `restarts` random joint values drawn with `seed`. Only the
        arms still unsolved are restarted, so unreachable targets cost the most.

        Args:
            target: positions (B, 3) (orientation free) or poses (B, 4, 4), in `frame`.
            q0: (B, 6) starting joints (e.g. the current ones), or None.
            frame: "world" (default) or "rcm".
            max_iterations: iteration cap per start.
            position_tolerance: success threshold on the tip distance (m).
            orientation_tolerance: success threshold on the rotation angle (rad), pose targets.
            orientation_weight: metres per radian that trade orientation against position.
            restarts: random starts (uniform within the limits) tried after the closed form.
            seed: seed of the numpy Generator for those starts (same seed, same result).

        Returns:
            IKResult; `success` is False for unreachable targets (beyond the insertion range or
            outside the joint limits), whose `q` is the closest configuration found.
        """
        self._check_frame(frame)
        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations: expected an int >= 1, got {max_iterations!r}")
        for name, v in (
            ("position_tolerance", position_tolerance),
            ("orientation_tolerance", orientation_tolerance),
            ("orientation_weight", orientation_weight),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v}")
        if not (isinstance(restarts, int) and restarts >= 0):
            raise ValueError(f"restarts: expected an int >= 0, got {restarts!r}")
        as_np = not torch.is_tensor(target)
        pos, rot = self._targets(target, frame)
        b = pos.shape[0]
        starts = []
        if q0 is not None:
            q_start = self._joints(q0, "q0")
            if q_start.shape[0] != b:
                raise ValueError(f"q0: expected {b} rows to match target, got {q_start.shape[0]}")
            starts.append(torch.clamp(q_start, self._lower, self._upper))
        starts += ["closed_form"] + ["random"] * restarts  # built only for unsolved arms
        rng = np.random.default_rng(seed)
        lo_np, hi_np = self.joint_limits

        args = (max_iterations, position_tolerance, orientation_tolerance, orientation_weight)
        lim = (self._lower, self._upper)
        best = None
        for start in starts:
            idx = (
                torch.arange(b, device=self.device)
                if best is None
                else (torch.nonzero(~best["success"]).squeeze(1))
            )
            if idx.numel() == 0:
                break
            rot_i = rot[idx] if rot is not None else None
            if isinstance(start, torch.Tensor):
                q_init = start[idx]
            elif start == "closed_form":
                q_init = closed_form_seed(pos[idx], rot_i, *lim)
            else:
                draw = rng.uniform(lo_np, hi_np, size=(idx.numel(), NUM_JOINTS))
                q_init = torch.as_tensor(draw, dtype=_F64, device=self.device)
            res = solve_dls(self._kinematics, q_init, pos[idx], rot_i, *lim, *args)
            if best is None:
                best = res
                continue
            w = orientation_weight
            old = best["position_error"][idx] + w * best["orientation_error"][idx]
            take = res["success"] | (res["position_error"] + w * res["orientation_error"] < old)
            best["iterations"][idx] += res["iterations"]
            for key in ("q", "success", "position_error", "orientation_error"):
                best[key][idx[take]] = res[key][take]
        return IKResult(**{k: self._out(v, as_np) for k, v in best.items()})

    # ----------------------------------------------------------------- velocity limits
    def limit_joint_step(self, q, q_target, dt: float):
        """Joint values one step of dt seconds from q toward q_target (both (B, 6)).

        The step is scaled uniformly (direction kept) so that no joint exceeds its speed limit,
        then projected into the joint limits.
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a positive number of seconds, got {dt!r}")
        a, b = self._joints(q, "q"), self._joints(q_target, "q_target")
        if a.shape != b.shape:
            raise ValueError(f"q_target: expected shape {tuple(a.shape)}, got {tuple(b.shape)}")
        dq = b - a
        ratio = (dq.abs() / (self._vmax * dt)).amax(dim=1).clamp(min=1.0)
        q_next = torch.clamp(a + dq / ratio[:, None], self._lower, self._upper)
        return self._out(q_next, not torch.is_tensor(q))

    def limit_cartesian_step(self, current, target, dt: float):
        """Tool-tip goal one step of dt seconds from `current` toward `target`.

        Positions (B, 3) or poses (B, 4, 4), both in one frame: the translation is capped at
        `velocity_limits.linear * dt` and, for poses, the rotation angle at `angular * dt`.
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a positive number of seconds, got {dt!r}")
        cur, tgt = self._tensor(current, "current"), self._tensor(target, "target")
        ok = (cur.ndim == 2 and cur.shape[1] == 3) or (cur.ndim == 3 and cur.shape[1:] == (4, 4))
        if cur.shape != tgt.shape or not ok:
            raise ValueError(
                "current, target: expected equal shapes (B, 3) or (B, 4, 4), got "
                f"{tuple(cur.shape)} and {tuple(tgt.shape)}"
            )
        p_cur = cur if cur.ndim == 2 else cur[:, :3, 3]
        p_tgt = tgt if tgt.ndim == 2 else tgt[:, :3, 3]
        dp = p_tgt - p_cur
        lin = self.velocity_limits.linear * dt
        dp = dp * (lin / dp.norm(dim=1, keepdim=True).clamp_min(1e-300)).clamp(max=1.0)
        if cur.ndim == 2:
            return self._out(p_cur + dp, not torch.is_tensor(current))
        check_rigid(cur, "current")
        check_rigid(tgt, "target")
        rel = rotvec(tgt[:, :3, :3] @ cur[:, :3, :3].transpose(1, 2))
        ang = self.velocity_limits.angular * dt
        rel = rel * (ang / rel.norm(dim=1, keepdim=True).clamp_min(1e-300)).clamp(max=1.0)
        out = cur.clone()
        out[:, :3, :3] = axis_angle_matrix(rel) @ cur[:, :3, :3]
        out[:, :3, 3] = p_cur + dp
        return self._out(out, not torch.is_tensor(current))
