"""The digital twin: a Pinocchio forward-dynamics simulation of the Panda driven only by what arrived.

Many twins (one per variant and channel seed) are stepped together, as
columns of ``(7, R)`` arrays, with Pinocchio's ``rneaInParallel`` and
``abaInParallel``. In each 1 ms slot a twin

1. takes in what the channel delivered in that slot (joint angles, gripper
   state, contact force): it never copies a received state into its own;
2. builds a reference from the delivered angles only: a quadratic through the
   last ``fit_points`` deliveries gives the angle, velocity and acceleration at
   the latest one, and the predictor carries it to the current slot
   (``extrapolate``: along that quadratic for at most ``horizon_s``, then held;
   ``hold``: the last delivered angle with zero velocity);
3. computes the controller torque tau = RNEA(q, v, a_ref + Kp e + Kd e_dot)
   (computed torque on its own model) minus J^T F_hat, the load it believes the
   object puts on the tool (paper Eq. tau), and
4. integrates its own dynamics: a = ABA(q, v, tau + J^T F), with F the load the
   twin's object actually exerts, v += a dt, q += v dt.

Its world has the task's object (from the information base the paper assumes
the digital world holds: masses, drawer rail). While the twin believes the
gripper is closed on the object, the object is attached and loads the tool
(the cube its weight; the drawer its rail damping and friction); the controller
compensates that load only while the last delivered contact force says there
is contact (||f|| > rho1). So a stale gripper state or force shows up as
reconstruction error. The object's pose is tracked too: attached objects follow
the tool; a released cube falls ballistically to the floor and stays.

Every joint of the arm is revolute with limits, so the configuration space is
Euclidean and ``pin.integrate(model, q, v*dt)`` is exactly ``q + v*dt``; the
constructor checks this and the batched update uses the sum
(``tests/test_twin.py`` compares it with ``pin.integrate``).

The twin is initialised at the log's first sample: the initial state the
paper's digital world renders before transmission starts (Sec. II-A).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from gsc_replay import robot
from gsc_replay.errors import ConfigError

GRAVITY = np.array([0.0, 0.0, -9.81])
ESTIMATORS = ("last3", "lsq", "kalman")
"""The twin's velocity/acceleration estimators (``TwinConfig.estimator``)."""
ESTIMATOR_FIELDS = ("estimator", "lsq_points", "lsq_window_s", "lsq_halflife_s", "kalman_jerk", "kalman_sigma_q")
KALMAN_PRIOR = (1.0, 100.0)
"""The Kalman filter's prior standard deviations of velocity (rad/s) and acceleration (rad/s^2) at its first
delivery (the angle's is ``kalman_sigma_q``): wide, so the first few deliveries decide."""
KIN_EVERY = 10
"""Slots between full evaluations of the tool kinematics used for object loads (see ``_tcp``)."""


@dataclass(frozen=True)
class TwinConfig:
    """Controller and predictor of the digital twin."""

    omega_n: float = 150.0
    """Natural frequency of the twin's tracking loop (rad/s): Kp = omega_n^2, Kd = 2 omega_n (critical damping)."""
    predictor: str = "extrapolate"
    """'extrapolate' (along the fitted quadratic, up to horizon_s) or 'hold' (last angle, zero velocity)."""
    fit_points: int = 3
    """Deliveries the velocity/acceleration estimate uses (2: velocity only; 3: with acceleration)."""
    fit_window_s: float = 0.05
    """Deliveries older than this (relative to the newest) are not used for the estimate (s; ``--fit-window-s``).

    Why this value: decision record 0012 (docs/decisions/)."""
    horizon_s: float = 0.05
    """How long 'extrapolate' follows the estimate before holding (s)."""
    object_model: bool = True
    """Simulate the task object's load and pose."""
    mass_error: float = 0.0
    """Model mismatch: the twin's own dynamics (its plant) has every link's mass and rotational inertia
    scaled by 1 + mass_error, while its controller keeps the nominal URDF model (0: no mismatch)."""
    viscous_friction: float = 0.0
    """Model mismatch: viscous joint friction b (N m s/rad) in the twin's plant, unknown to its controller."""
    coulomb_friction: float = 0.0
    """Model mismatch: Coulomb joint friction c (N m) in the twin's plant, unknown to its controller."""
    estimator: str = "kalman"
    """How the delivered angles give the reference's angle, velocity and acceleration at the newest delivery:
    'last3' (divided differences of the last ``fit_points`` deliveries: exact with clean angles one slot apart,
    but it amplifies angle noise and spoils on two deliveries one slot apart), 'lsq' (a weighted least-squares
    polynomial of degree ``fit_points - 1`` over the deliveries within ``lsq_window_s``) or
    'kalman' (a constant-acceleration Kalman filter per joint over the deliveries, reset after a gap longer
    than ``fit_window_s``). The default since the dataset's sensors are a real Franka's: 'kalman' (why:
    decision record 0007 (docs/decisions/))."""
    lsq_points: int = 32
    """'lsq': the most recent deliveries the fit may use (3..64)."""
    lsq_window_s: float = 0.024
    """'lsq': deliveries older than this (relative to the newest) are not used (s; in place of fit_window_s).

    A span in time rather than a count, so that a sender that delivers more often gives the fit more
    samples over the same span (less noise, the same curvature bias): Wired stays the best variant."""
    lsq_halflife_s: float = 0.0
    """'lsq': a delivery's weight halves every this many seconds of age (0: equal weights)."""
    kalman_jerk: float = 100.0
    """'kalman': spectral density of the white jerk driving the model (rad^2/s^5).

    Why this value: decision record 0040 (docs/decisions/), which supersedes 0003."""
    kalman_sigma_q: float = 1.3e-5
    """'kalman': standard deviation of the delivered angles' noise (rad; a Franka in motion, as the franka sensor
    profile: ~1.3e-5; at rest ~5.5e-6)."""

    def __post_init__(self) -> None:
        if not self.omega_n > 0 or self.omega_n * 1e-3 > 1.0:
            raise ConfigError(f"twin omega_n = {self.omega_n!r} must be in (0, 1000] rad/s for a stable 1 ms step")
        if self.predictor not in ("extrapolate", "hold"):
            raise ConfigError(f"twin predictor {self.predictor!r} is not one of: extrapolate, hold")
        if self.fit_points not in (1, 2, 3):
            raise ConfigError(f"twin fit_points must be 1, 2 or 3, got {self.fit_points!r}")
        if not (math.isfinite(self.fit_window_s) and 1e-3 <= self.fit_window_s <= 10):
            raise ConfigError(f"twin fit_window_s = {self.fit_window_s!r} is out of range; it must be in "
                              "[0.001, 10] s (at least one slot)")
        if not self.horizon_s >= 0:
            raise ConfigError("twin horizon_s must be >= 0")
        if not (math.isfinite(self.mass_error) and -0.9 <= self.mass_error <= 10):
            raise ConfigError(f"twin mass_error = {self.mass_error!r} is out of range; it must be in [-0.9, 10]")
        for name in ("viscous_friction", "coulomb_friction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 100):
                raise ConfigError(f"twin {name} = {v!r} is out of range; it must be in [0, 100]")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"twin estimator {self.estimator!r} is not one of: {', '.join(ESTIMATORS)}")
        if not (isinstance(self.lsq_points, int) and 3 <= self.lsq_points <= 64):
            raise ConfigError(f"twin lsq_points must be an integer in 3..64, got {self.lsq_points!r}")
        if not (math.isfinite(self.lsq_window_s) and 1e-3 <= self.lsq_window_s <= 10):
            raise ConfigError(f"twin lsq_window_s = {self.lsq_window_s!r} is out of range; it must be in [0.001, 10] s")
        if not (math.isfinite(self.lsq_halflife_s) and self.lsq_halflife_s >= 0):
            raise ConfigError(f"twin lsq_halflife_s = {self.lsq_halflife_s!r} must be >= 0 s (0: equal weights)")
        for name in ("kalman_jerk", "kalman_sigma_q"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"twin {name} = {v!r} must be a positive number")

    @property
    def mismatch(self) -> bool:
        return bool(self.mass_error or self.viscous_friction or self.coulomb_friction)

    @property
    def kp(self) -> float:
        return self.omega_n**2

    @property
    def kd(self) -> float:
        return 2 * self.omega_n

    def as_dict(self) -> dict:
        """The settings (and derived gains); the estimator's only when it is not 'last3', so that the stores
        and content keys of runs with the default estimator are unchanged."""
        d = asdict(self)
        if self.estimator == "last3":
            for k in ESTIMATOR_FIELDS:
                d.pop(k)
        return {**d, "kp": self.kp, "kd": self.kd}


@dataclass(frozen=True)
class ObjectSpec:
    """The task object as the digital world's information base knows it."""

    kind: str  # "cube" | "drawer" | "none"
    start_m: np.ndarray
    mass_kg: float = 0.0875
    half_size_m: float = 0.025
    rail_axis: np.ndarray = field(default_factory=lambda: np.array([-1.0, 0.0, 0.0]))
    rail_travel_m: float = 0.30
    rail_damping: float = 8.0
    rail_friction_n: float = 2.0
    attach_radius_m: float = 0.03


def object_from_metadata(meta: dict) -> ObjectSpec:
    """The object of a recorded episode (``none`` for a log without one)."""
    task = meta.get("task")
    start = meta.get("object_start_m")
    if task is None or start is None:
        return ObjectSpec("none", np.zeros(3))
    p0 = np.array([float(v) for v in start.split(",")])
    if task in ("pick_place", "pick_toss"):
        return ObjectSpec("cube", p0)
    if task == "push_pull":
        return ObjectSpec("drawer", p0)
    return ObjectSpec("none", p0)


class TwinBatch:
    """R digital twins stepped together.

    Args:
        n: number of twins (columns).
        q0, v0: the shared initial state, shape (7,).
        cfg: controller and predictor settings.
        obj: the task object.
        rho1_n: contact threshold on the delivered force norm.
        threads: threads for Pinocchio's parallel algorithms.
    """

    def __init__(self, n: int, q0, v0, cfg: TwinConfig, obj: ObjectSpec, rho1_n: float = 0.05,
                 threads: int = 2, dt_s: float = 1e-3, desc: robot.RobotDescription | None = None):
        import pinocchio as pin  # noqa: PLC0415 - heavy (about 0.1 s): `gsc-replay --help` does not load it

        self.pin = pin
        self.desc = desc
        self.model = robot.load_model(with_fingers=False, desc=desc)
        if not (self.model.nq == self.model.nv == 7 and all(
                j.shortname().startswith("JointModelR") and "Unbounded" not in j.shortname()
                for j in self.model.joints[1:])):
            raise ConfigError("twin model is not a chain of bounded revolute joints; q + v dt would be wrong")
        self.data = self.model.createData()
        self.pool = pin.ModelPool(self.model, max(1, threads))
        # The plant the twin integrates: the controller's model unless a mismatch is asked for.
        self.plant, self.plant_data, self.plant_pool = self.model, self.data, self.pool
        if cfg.mismatch and cfg.mass_error:
            self.plant = robot.load_model(with_fingers=False, desc=desc)
            f = 1.0 + cfg.mass_error
            for i in range(1, self.plant.njoints):
                Y = self.plant.inertias[i]
                self.plant.inertias[i] = pin.Inertia(Y.mass * f, Y.lever, Y.inertia * f)
            self.plant_data = self.plant.createData()
            self.plant_pool = pin.ModelPool(self.plant, max(1, threads))
        self.threads = max(1, threads)
        ee_frame = robot.EE_FRAME if desc is None else desc.ee_frame
        self.ee = self.model.getFrameId(ee_frame)
        self.kin = robot.BatchKinematics(ee_frame, desc)
        self._kin_age = np.full(n, KIN_EVERY)
        self._kin_pos = np.zeros((n, 3))
        self._kin_jac = np.zeros((n, 3, 7))
        self._kin_q = np.zeros((n, 7))
        self.cfg, self.obj, self.dt = cfg, obj, dt_s
        self.rho1: float | np.ndarray = rho1_n  # an array over the twins of several episodes (see stack)
        self._kp, self._kd = cfg.kp, cfg.kd  # the gains, read every slot
        self._weight = obj.mass_kg * GRAVITY  # the cube's weight (N), the load of a lifted cube
        self.n = n
        self.q = np.tile(np.asarray(q0, float)[:, None], (1, n))
        self.v = np.tile(np.asarray(v0, float)[:, None], (1, n))
        self.a = np.zeros((7, n))
        # delivered-angle history, newest last: times (n, H) s and angles (n, H, 7)
        H = cfg.lsq_points if cfg.estimator == "lsq" else 3
        self.h_t = np.full((n, H), -np.inf)  # no delivery yet: the reference holds q0
        self.h_q = np.tile(np.asarray(q0, float), (n, H, 1))
        self._shift = [*range(1, H), H - 1]
        # 'kalman': the estimate at the newest delivery, (angle, velocity, acceleration) x joint, and its
        # covariance, shared by the joints (the same model and noise for each): (n, 3, 7) and (n, 3, 3)
        self.kx = np.zeros((n, 3, 7))
        self.kx[:, 0] = np.asarray(q0, float)
        self.kP = np.zeros((n, 3, 3))
        self._kalman_prior = np.diag([1.0, KALMAN_PRIOR[0] ** 2, KALMAN_PRIOR[1] ** 2])
        self._kalman_buffers: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._all_delivered = False  # every row has had a delivery (then it stays so: h_t only gets later times)
        # 'kalman' with 'extrapolate' reads only the newest delivery's time: no history to shift
        self._history = cfg.estimator != "kalman" or cfg.predictor == "hold"
        self.gripper_closed = np.zeros(n, dtype=bool)
        self.contact_known = np.zeros(n, dtype=bool)
        self.attached = np.zeros(n, dtype=bool)
        self.obj_pos = np.tile(obj.start_m, (n, 1))
        self.obj_vel = np.zeros((n, 3))
        self.attach_offset = np.zeros((n, 3))
        self.handle_ref = np.zeros((n, 3))
        self.tcp_ref = np.zeros((n, 3))
        self._obj_start: np.ndarray | None = None  # per-row object start positions (stacked twins), else obj's
        self._ref_memo: tuple | None = None  # (t_s, reference(t_s)) until angles are next delivered

    _ROW_STATE = ("_kin_age", "_kin_pos", "_kin_jac", "_kin_q", "h_t", "h_q", "kx", "kP", "gripper_closed",
                  "contact_known", "attached", "obj_pos", "obj_vel", "attach_offset", "handle_ref", "tcp_ref")
    """The per-twin state, twin by twin along axis 0 (q, v and a are (7, n): twin by twin along axis 1)."""

    @classmethod
    def stack(cls, twins: list[TwinBatch]) -> TwinBatch:
        """One batch of the twins of several fresh batches (the same settings and object, but for its start), in
        order: each keeps its state, object start and contact threshold, and steps as it would alone (every
        computation of a slot is per twin: Pinocchio's per column, numpy's elementwise or per twin). Its
        ``receive`` then takes each twin's own angles, gripper state and force norm (arrays over the twins)."""
        first = twins[0]
        obj0 = {k: v for k, v in first.obj.__dict__.items() if k != "start_m"}
        for tw in twins:
            same_obj = {k: v for k, v in tw.obj.__dict__.items() if k != "start_m"}
            if (tw.cfg != first.cfg or tw.desc != first.desc
                    or tw.dt != first.dt or tw.threads != first.threads or tw._obj_start is not None
                    or any(not np.array_equal(same_obj[k], obj0[k]) for k in obj0)):
                raise ConfigError("stacked twins need one twin configuration and one object (its start aside)")
        new = cls.__new__(cls)
        new.__dict__.update(first.__dict__)
        new.n = sum(tw.n for tw in twins)
        for name in ("q", "v", "a"):
            setattr(new, name, np.concatenate([getattr(tw, name) for tw in twins], axis=1))
        for name in cls._ROW_STATE:
            setattr(new, name, np.concatenate([getattr(tw, name) for tw in twins], axis=0))
        new._obj_start = np.concatenate([np.tile(tw.obj.start_m, (tw.n, 1)) for tw in twins])
        rho = np.concatenate([np.full(tw.n, float(tw.rho1)) for tw in twins])
        new.rho1 = float(rho[0]) if np.all(rho == rho[0]) else rho
        new._kalman_buffers = {}
        new._all_delivered = False
        new._ref_memo = None
        return new

    def keep_first(self, m: int) -> None:
        """Keep only the first ``m`` twins (the others are no longer stepped nor read): each kept twin's state is
        unchanged, and it steps on as it did (every computation of a slot is per twin, see :meth:`stack`)."""
        if not 1 <= m <= self.n:
            raise ValueError(f"keep_first({m}) on a batch of {self.n} twins")
        if m == self.n:
            return
        for name in ("q", "v", "a"):
            setattr(self, name, getattr(self, name)[:, :m].copy())
        for name in self._ROW_STATE:
            setattr(self, name, getattr(self, name)[:m].copy())
        if self._obj_start is not None:
            self._obj_start = self._obj_start[:m].copy()
        if isinstance(self.rho1, np.ndarray):
            self.rho1 = self.rho1[:m].copy()
        self.n = m
        self._ref_memo = None

    # -- messages ------------------------------------------------------------
    def receive(self, t_s: float, rows_q: np.ndarray, q: np.ndarray, rows_g: np.ndarray, closed: bool | np.ndarray,
                rows_f: np.ndarray, fnorm: float | np.ndarray) -> None:
        """Take in the features the channel delivered in this slot (boolean row masks).

        ``q`` ``(7,)``, ``closed`` and ``fnorm`` are the robot's, for every twin; or, for twins of several
        episodes (:meth:`stack`), each twin's own: ``(n, 7)``, ``bool (n,)`` and ``(n,)``."""
        # (np.count_nonzero and .nonzero() for .any() and np.flatnonzero: the same answers for less call overhead)
        per_twin = np.ndim(q) == 2
        r = rows_q.nonzero()[0]
        if r.size:
            self._ref_memo = None  # the reference follows the delivered angles only
            z = np.asarray(q, float)
            if self.cfg.estimator == "kalman":
                self._kalman_update(t_s, r, z[r] if per_twin else z)
            if self._history:
                shift = self._shift
                self.h_t[r] = self.h_t[r][:, shift]
                self.h_q[r] = self.h_q[r][:, shift]
                self.h_q[r, -1] = z[r] if per_twin else q
            self.h_t[r, -1] = t_s
        if np.count_nonzero(rows_g):
            self.gripper_closed[rows_g] = np.asarray(closed)[rows_g] if per_twin else closed
        if np.count_nonzero(rows_f):
            contact = np.asarray(fnorm) > self.rho1
            self.contact_known[rows_f] = contact[rows_f] if per_twin else contact

    def _kalman_update(self, t_s: float, r: np.ndarray, z: np.ndarray) -> None:
        """Carry the rows' Kalman estimates from their last delivery to ``t_s`` and take in the angles ``z``.

        Constant-acceleration model per joint, x = (q, v, a), driven by white jerk of density ``kalman_jerk``,
        over the irregular time since the last delivery; a row without a delivery within ``fit_window_s``
        starts again from ``z`` at rest with the wide prior :data:`KALMAN_PRIOR`. ``r``: the rows' indices;
        ``z``: ``(7,)``, or ``(len(r), 7)``, each row's own angles.
        """
        cfg = self.cfg
        d = t_s - self.h_t[r, -1]  # inf for a row's first delivery
        fresh = np.isfinite(d) & (d <= cfg.fit_window_s)
        k = len(r)
        all_fresh = np.count_nonzero(fresh) == k
        if not all_fresh:
            d = np.where(fresh, d, 0.0)
        # F (k, 3, 3) and Q (k, 3, 3) entry by entry (the same values as stacking them; this runs every slot), in
        # buffers kept per row count: F's ones and zeros stay, every other entry is written here
        d2 = d**2
        d3 = d**3
        d4 = d**4
        Fm, FmT, Qm = self._kalman_buffers.get(k) or self._new_kalman_buffers(k)
        Fm[:, 0, 1] = Fm[:, 1, 2] = d
        Fm[:, 0, 2] = d * d / 2
        j = cfg.kalman_jerk
        Qm[:, 0, 0] = j * (d**5 / 20)
        Qm[:, 0, 1] = Qm[:, 1, 0] = j * (d4 / 8)
        Qm[:, 0, 2] = Qm[:, 2, 0] = j * (d3 / 6)
        Qm[:, 1, 1] = j * (d3 / 3)
        Qm[:, 1, 2] = Qm[:, 2, 1] = j * (d2 / 2)
        Qm[:, 2, 2] = j * d
        x = Fm @ self.kx[r]
        P = Fm @ self.kP[r] @ FmT + Qm
        r2 = cfg.kalman_sigma_q**2
        if not all_fresh:
            # a first delivery (or one after a long gap): at rest, with the wide prior
            x[~fresh] = 0.0
            x[~fresh, 0] = z if z.ndim == 1 else z[~fresh]
            P[~fresh] = self._kalman_prior  # the update pins the angle to z
        K = P[:, :, 0] / (P[:, 0, 0] + r2)[:, None]  # (k, 3): gain of the angle measurement
        x += K[:, :, None] * ((z[None, :] if z.ndim == 1 else z) - x[:, 0])[:, None, :]
        P = P - K[:, :, None] * P[:, 0, None, :]
        self.kx[r], self.kP[r] = x, 0.5 * (P + P.transpose(0, 2, 1))

    def _new_kalman_buffers(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (its ones and zeros set), F transposed (a view) and Q for ``k`` rows, kept for the next update."""
        Fm = np.zeros((k, 3, 3))
        Fm[:, 0, 0] = Fm[:, 1, 1] = Fm[:, 2, 2] = 1.0
        out = self._kalman_buffers[k] = (Fm, Fm.transpose(0, 2, 1), np.empty((k, 3, 3)))
        return out

    def _every_row_delivered(self) -> bool:
        """Every row has had a delivery (its newest delivery time is finite); once so, always so."""
        if not self._all_delivered:
            self._all_delivered = bool(np.isfinite(self.h_t[:, -1]).all())
        return self._all_delivered

    def estimate(self):
        """The angle, velocity and acceleration at the newest delivery, each ``(n, 7)``, and its time ``(n,)``.

        The velocity is that of the slot-discrete trajectory of a semi-implicit Euler integrator (see
        :meth:`reference`): the backward difference a 1 kHz log holds, v = q'(t) - q''(t) dt / 2 for a
        quadratic. A row without a usable delivery has velocity and acceleration 0 (and time -inf when it has
        none at all: the reference holds its initial angle).
        """
        cfg = self.cfg
        if cfg.estimator == "lsq":
            return self._estimate_lsq()
        if cfg.estimator == "kalman":
            t2 = self.h_t[:, -1]
            x = self.kx
            if self._every_row_delivered():  # the np.where below would keep every value
                return t2, x[:, 0].copy(), x[:, 1] - x[:, 2] * (self.dt / 2), x[:, 2].copy()
            order = np.isfinite(t2)[:, None]
            v = np.where(order, x[:, 1] - x[:, 2] * (self.dt / 2), 0.0)
            return t2, x[:, 0].copy(), v, np.where(order, x[:, 2], 0.0)
        t0, t1, t2 = self.h_t[:, -3], self.h_t[:, -2], self.h_t[:, -1]
        q0, q1, q2 = self.h_q[:, -3], self.h_q[:, -2], self.h_q[:, -1]
        fin2 = np.isfinite(t2)
        use1 = fin2 & np.isfinite(t1) & (cfg.fit_points >= 2)
        use1 &= np.where(use1, t2 - t1, np.inf) <= cfg.fit_window_s
        use0 = use1 & np.isfinite(t0) & (cfg.fit_points >= 3)
        use0 &= np.where(use0, t2 - t0, np.inf) <= cfg.fit_window_s
        d21 = np.where(use1, t2 - t1, 1.0)[:, None]
        v21 = np.where(use1[:, None], (q2 - q1) / d21, 0.0)
        d10 = np.where(use0, t1 - t0, 1.0)[:, None]
        d20 = np.where(use0, t2 - t0, 2.0)[:, None]
        v10 = (q1 - q0) / d10
        acc = np.where(use0[:, None], (v21 - v10) / (0.5 * d20), 0.0)
        return t2, q2, v21, acc

    def _estimate_lsq(self):
        """'lsq': a weighted least-squares polynomial through the deliveries in the window, at the newest.

        Degree ``min(fit_points, deliveries in the window) - 1``; the basis is (1, u, u^2 / 2) in slots
        u = (t - t_newest) / dt, so the normal equations stay well conditioned; one (n, 3, 3) solve.
        """
        cfg, dt = self.cfg, self.dt
        h_t, h_q = self.h_t, self.h_q
        t2 = h_t[:, -1]
        fin2 = np.isfinite(t2)
        age = np.where(fin2[:, None], t2[:, None] - h_t, np.inf)  # (n, H) s, inf for empty slots
        ok = np.isfinite(age) & (age <= cfg.lsq_window_s + 1e-9)
        ok[:, -1] = True  # the newest delivery (or, with none, the initial angle) always counts
        age[:, -1] = 0.0
        w = ok.astype(float)
        if cfg.lsq_halflife_s > 0:
            w *= np.exp2(-np.where(ok, age, 0.0) / cfg.lsq_halflife_s)
        u = np.where(ok, -age, 0.0) / dt
        X = np.stack([np.ones_like(u), u, u * u / 2], -1)  # (n, H, 3)
        A = np.einsum("nh,nhi,nhj->nij", w, X, X)
        B = np.einsum("nh,nhi,nhj->nij", w, X, h_q)  # (n, 3, 7)
        # lower the degree where the window holds too few deliveries: the unused coefficients are 0
        deg = np.minimum(ok.sum(axis=1), cfg.fit_points) - 1
        for i in (1, 2):
            drop = deg < i
            A[drop, i, :] = 0.0
            A[drop, :, i] = 0.0
            A[drop, i, i] = 1.0
            B[drop, i, :] = 0.0
        c = np.linalg.solve(A, B)
        acc = c[:, 2] / (dt * dt)
        v = c[:, 1] / dt - acc * (dt / 2)
        return t2, c[:, 0], v, acc

    # -- reference ---------------------------------------------------------------
    def reference_memo(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`reference` at ``t_s``, computed once until angles are next delivered (it reads only the
        deliveries and ``t_s``): the envs of a shared batch and the step ask for it in the same slot. The
        arrays are shared; callers must not change them."""
        memo = self._ref_memo
        if memo is None or memo[0] != t_s:
            with np.errstate(invalid="ignore", divide="ignore"):  # inf - inf only in rows masked out
                memo = self._ref_memo = (t_s, *self.reference(t_s))
        return memo[1], memo[2], memo[3]

    def reference(self, t_s: float):
        """Feedback reference at the state's time ``t_s - dt`` and feed-forward acceleration, ``(7, n)`` each.

        The delivered angles define, around the newest delivery (t2, q2), the
        slot-discrete trajectory of a semi-implicit Euler integrator,
        p(k) = q2 + v k dt + a dt^2 k (k + 1) / 2 with velocity v + a k dt,
        where q2, v and a are the estimator's (:meth:`estimate`; 'last3': the
        newest angle, the backward difference of the last two deliveries and
        the divided difference of the last three). Its feedback terms are taken
        at the twin's state time and ``a`` is fed forward, so with every message
        delivered the twin reproduces a log whose velocities are backward
        differences (as a 1 kHz controller's are) to rounding error.
        """
        cfg, dt = self.cfg, self.dt
        if cfg.predictor == "hold":
            q2 = self.h_q[:, -1]
            zeros = np.zeros_like(q2)
            return q2.T, zeros.T, zeros.T
        t2, q2, v21, acc = self.estimate()
        t_state = t_s - dt
        age = t_state - t2 if self._every_row_delivered() else np.where(np.isfinite(t2), t_state - t2, np.inf)
        # Follow the estimate for at most horizon_s, and per joint only until its
        # velocity would change sign (a decelerating joint stops, it does not turn back).
        k_stop = np.where(v21 * acc < 0, -v21 / (acc * dt), np.inf)
        k_max = np.minimum(cfg.horizon_s / dt, k_stop)
        age_k = (age / dt)[:, None]
        k = np.minimum(age_k, k_max)
        q_fb = q2 + v21 * k * dt + acc * dt * dt * k * (k + 1) / 2
        fresh = age_k <= k_max
        v_fb = np.where(fresh, v21 + acc * k * dt, 0.0)
        a_ff = np.where(fresh, acc, 0.0)
        return q_fb.T, v_fb.T, a_ff.T

    # -- object ----------------------------------------------------------------------
    def _tcp(self, cols: np.ndarray):
        """Tool position, velocity and translational Jacobian of the given twins.

        The kinematics are evaluated every ``KIN_EVERY`` slots and carried to
        first order in between (pos = pos_k + J_k (q - q_k)); the Jacobian
        changes by well under 1 % in 10 ms of arm motion, and the load and its
        compensation use the same Jacobian, so this shortcut adds no mismatch.
        """
        stale = cols[self._kin_age[cols] >= KIN_EVERY]
        if stale.size:
            pos, jac = self.kin(self.q[:, stale].T)
            self._kin_pos[stale], self._kin_jac[stale] = pos, jac
            self._kin_q[stale] = self.q[:, stale].T
            self._kin_age[stale] = 0
        jac = self._kin_jac[cols]
        pos = self._kin_pos[cols] + np.einsum("kij,kj->ki", jac, self.q[:, cols].T - self._kin_q[cols])
        vel = np.einsum("kij,jk->ki", jac, self.v[:, cols])
        return pos, vel, jac

    def _object_forces(self):
        """Joint torques of the load the object puts on the tool, and of the controller's compensation."""
        obj = self.obj
        tau_load = np.zeros((7, self.n))
        tau_comp = np.zeros((7, self.n))
        if not self.cfg.object_model or obj.kind == "none":
            return tau_load, tau_comp
        want = self.gripper_closed | self.attached | self.contact_known
        cols = want.nonzero()[0]
        if cols.size == 0:
            return tau_load, tau_comp
        pos, vel, jac = self._tcp(cols)
        closed = self.gripper_closed[cols]
        was = self.attached[cols]
        gap = pos - self.obj_pos[cols]
        # the norm as the reduction np.linalg.norm makes (the same numbers, without its per-call overhead)
        near = np.sqrt(np.add.reduce(gap * gap, axis=1)) <= obj.attach_radius_m
        # Holding: the gripper believed closed around the object, or closed while a delivered
        # force says there is contact (then the object is taken to be in the hand).
        told = self.contact_known[cols]
        # The cube rests on the floor until lifted, so it may attach on closing; the drawer
        # couples to the hand only once the fingers touch its handle (a delivered force says so).
        now = closed & (was | told | (near if obj.kind == "cube" else False))
        new = now & ~was
        if np.count_nonzero(new):
            off = self.obj_pos[cols[new]] - pos[new]
            off[~near[new]] = 0.0
            self.attach_offset[cols[new]] = off
            self.handle_ref[cols[new]] = self.obj_pos[cols[new]]
            self.tcp_ref[cols[new]] = pos[new]
        released = was & ~now
        self.attached[cols] = now
        if np.count_nonzero(released):
            self.obj_vel[cols[released]] = vel[released] if obj.kind == "cube" else 0.0
        F = np.zeros((len(cols), 3))
        F_model: np.ndarray
        if obj.kind == "cube":
            F_model = self._weight  # (3,): broadcast over the rows below
        else:
            s = vel @ obj.rail_axis
            mag = -(obj.rail_damping * s + obj.rail_friction_n * np.tanh(s / 1e-3))
            F_model = mag[:, None] * obj.rail_axis[None, :]
        if obj.kind == "cube":
            # the cube loads the tool only once it is off the floor
            lifted = self.obj_pos[cols, 2] > obj.half_size_m + 1e-3
            F[now & lifted] = F_model
            knows = self.contact_known[cols] & closed & lifted
        else:
            F[now] = F_model[now]
            knows = self.contact_known[cols] & closed
        F_hat = np.where(knows[:, None], F_model, 0.0)  # (len(cols), 3) for either object
        tau_load[:, cols] = np.einsum("kij,ki->jk", jac, F)
        tau_comp[:, cols] = np.einsum("kij,ki->jk", jac, F_hat)
        # object pose follows the tool while attached
        if obj.kind == "cube":
            self.obj_pos[cols[now]] = pos[now] + self.attach_offset[cols[now]]
        else:
            d = (pos[now] - self.tcp_ref[cols[now]]) @ obj.rail_axis
            start = obj.start_m if self._obj_start is None else self._obj_start[cols[now]]
            start_open = (self.handle_ref[cols[now]] - start) @ obj.rail_axis
            opening = np.clip(start_open + d, 0.0, obj.rail_travel_m)
            self.obj_pos[cols[now]] = start + opening[:, None] * obj.rail_axis
        return tau_load, tau_comp

    def _free_objects(self) -> None:
        if self.obj.kind != "cube":
            return
        free = ~self.attached
        floor = self.obj.half_size_m
        flying = free & ((self.obj_pos[:, 2] > floor + 1e-6) | (self.obj_vel[:, 2] > 0))
        if np.count_nonzero(flying):
            self.obj_vel[flying] += GRAVITY * self.dt
            self.obj_pos[flying] += self.obj_vel[flying] * self.dt
            landed = flying & (self.obj_pos[:, 2] <= floor)
            self.obj_pos[landed, 2] = floor
            self.obj_vel[landed] = 0.0

    # -- dynamics ----------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        """Advance every twin by one slot to time ``t_s``."""
        pin = self.pin
        q_fb, v_fb, a_ff = self.reference_memo(t_s)
        a_des = a_ff + self._kp * (q_fb - self.q) + self._kd * (v_fb - self.v)
        tau_load, tau_comp = self._object_forces()
        cfg = self.cfg
        if cfg.viscous_friction or cfg.coulomb_friction:
            tau_load = tau_load - cfg.viscous_friction * self.v - cfg.coulomb_friction * np.sign(self.v)
        if self.n == 1:
            # rneaInParallel returns wrong torques for a batch of one (pin 4.1): use the serial call
            q, v = self.q[:, 0], self.v[:, 0]
            tau = pin.rnea(self.model, self.data, q, v, a_des[:, 0])[:, None] - tau_comp
            self.a = pin.aba(self.plant, self.plant_data, q, v, (tau + tau_load)[:, 0]).copy()[:, None]
        else:
            tau = pin.rneaInParallel(self.threads, self.pool, self.q, self.v, a_des) - tau_comp
            pin.abaInParallel(self.threads, self.plant_pool, self.q, self.v, tau + tau_load, self.a)
        self.v = self.v + self.a * self.dt
        self.q = self.q + self.v * self.dt  # == pin.integrate on this Euclidean configuration space
        self._free_objects()
        self._kin_age += 1
