"""Pose graph back-end: odometry chain, robust loop closures, optional GNSS, iSAM2 then final LM.

Frames and conventions
----------------------
* ``map``: the odometry frame of KISS-ICP. Node ``k`` (an integer key ``k`` in GTSAM) is the
  keypose ``T_map_k``, a :class:`gtsam.Pose3`. The first node has a tight prior at its odometry
  pose, so the optimised map frame is the odometry frame, anchored at the first keypose.
* A relative pose ``T_i_j = inv(T_map_i) @ T_map_j`` is the pose of keypose ``j`` in keypose
  ``i``'s frame: a point ``p_j`` in ``j``'s frame is ``T_i_j @ p_j`` in ``i``'s frame. This is the
  ``measured`` of ``BetweenFactorPose3(i, j, T_i_j)``, whose error is
  ``Log(inv(T_i_j) @ inv(x_i) @ x_j)``.
* Tangent vectors, sigmas and 6x6 information matrices are ordered ROTATION FIRST (rad), then
  translation (m), in the body frame of the pose: GTSAM's ``Pose3`` convention, where
  ``x.retract(xi) = x @ Expmap(xi)``. (A g2o file orders them the other way;
  :func:`gtsam.writeG2o` reorders on writing.)
* ``enu``: a local east-north-up frame of the GNSS fixes. ``T_enu_map`` (the map frame's pose in
  ENU) is unknown and is estimated in the graph as an extra ``Pose3`` variable.

Factors
-------
* Odometry: ``BetweenFactorPose3(k-1, k, inv(odom_{k-1}) @ odom_k)`` with diagonal noise that
  grows with the distance ``d`` travelled between the two keyposes:
  rotation sigma ``max(floor, rot_deg_per_sqrt_m * sqrt(d))`` (a random walk in heading, as
  scan-matching error accumulates per scan) and translation sigma ``max(floor, trans_frac * d)``
  (a scale error proportional to distance, as ICP in repetitive rows slips along the row).
  Where scans are missing between the two keyposes (``gap_s`` seconds of them, see
  ``scan_clock.py``) the odometry across the gap is an extrapolation: each sigma grows, added
  in quadrature, by ``odom_gap_rot_sigma_deg_per_s`` and ``odom_gap_trans_sigma_m_per_s`` times
  the gap, so a loop can move a bridge that settled a trunk off without bending the rows.
  Where the odometry jumped between them (``jump_m``, ``jump_deg``, see ``submaps.py``), each
  sigma grows, in quadrature, by the jump itself: it may be all error.
* Loops: ``BetweenFactorPose3(i, j, T_i_j)`` with the Gaussian model of the given information,
  wrapped in a robust M-estimator applied to the whitened (Mahalanobis) error norm, in two stages:

  1. While mapping (iSAM2) and in the first pass of :meth:`PoseGraph.optimize`: the convex
     ``online_kernel`` (Huber). When a loop arrives, the graph has drifted by metres while the
     loop's registration is good to centimetres: its whitened residual is in the tens. A
     non-convex kernel such as Cauchy then gives the first true loops weights near 0.001 and the
     map never moves (measured: ATE 0.51 m -> 0.45 m with Cauchy, -> 0.13 m with Huber, on the
     test scene of ``tests/test_mapping.py``). Huber's influence stays constant, so the map
     converges, and its solution is unique.
  2. The final pass re-solves from that solution with ``loop_kernel`` (Cauchy): its influence
     falls off as ``1/r``, so a false loop that survived verification, now far from the agreed
     map, pulls little, where Huber would still bend it. The width is 3 whitened sigmas, not
     SC-A-LOAM's 1: its loops have a loose fixed 0.5 m sigma, ours the registration's centimetres,
     and odometry that drifts more than its noise model says leaves true loops a few sigmas off
     (width 1 gave them weights of 0.03-0.6 and kept 7 cm of ATE where width 3 kept 1.5 cm, on
     the scene of ``tests/test_mapping.py``). A false loop a row away is still 50+ sigmas off.

  ``"none"`` is plain least squares, for comparison. A correct loop with an honest information
  matrix has a whitened residual near ``sqrt(6) ~ 2.4``; :meth:`PoseGraph.loop_residuals` and
  :meth:`PoseGraph.loop_weights` expose what the final pass made of each loop.
* GNSS: :func:`gnss_position_factor`, a Python ``CustomFactor`` on ``(T_enu_map, x_i)`` with error
  ``T_enu_map @ x_i @ lever_arm - enu`` (3-vector, metres; the lever arm is ``gnss.lever_arm_m``
  of the map config, carried along the odometry from the keypose's stamp to the fix's: a robot at
  1.3 m/s covers 13 cm in the 0.1 s a fix may be from its keypose) and analytic Jacobians, Gaussian noise
  from the fix's covariance (eigenvalues floored at ``gnss_min_sigma_m``) in a robust kernel
  (Huber by default: fixes are mostly good, multipath outliers are bounded).

GNSS alignment
--------------
Fixes are buffered until at least ``gnss_init_min_fixes`` exist and they span
``gnss_init_min_spread_m`` horizontally. ``T_enu_map`` is then initialised by a yaw-plus-translation
least-squares fit (2-D Kabsch/Umeyama without scale) of the current keypose estimates to the fixes;
a yaw-only fit stays well posed for fixes along one straight row, where a full 3-D rotation is not.
The graph then refines all six degrees of freedom; a prior on roll and pitch of ``T_enu_map``
(sigma ``gnss_tilt_sigma_deg``, yaw and translation free) keeps the problem well posed while the
fixes lie on a line. The buffered fixes and every later one become factors.

Solving
-------
While mapping, :meth:`PoseGraph.update` runs an incremental :class:`gtsam.ISAM2` step with the
factors added since the previous call (plus ``isam2_extra_updates`` iterations when loops or GNSS
arrived, as one step does not absorb a large correction). A new keypose starts at the current
estimate of the previous one composed with the odometry delta, so it is consistent with the
corrections so far. :meth:`PoseGraph.optimize` runs a final batch Levenberg-Marquardt over the
whole graph from the current estimate, in up to three passes: the online kernel on the loops,
then the final one (Factors, above), then, where the loops show the odometry's heading drifting
more than its configured rotation sigma allows, once more with the sigma they measure.

The odometry's rotation sigma from the loops
--------------------------------------------
The rotation sigma (``odom_rot_sigma_deg_per_sqrt_m``, 0.1 deg per sqrt(m): 1 deg over 100 m)
suits an odometry that holds its heading. One that drifts more, and the loops then bend the map
the wrong way: its factors let a row slide sideways by metres (``odom_trans_sigma_frac``, 2 %)
more readily than turn by a degree, so the loops' correction goes into the rows' positions
rather than their heading. On the test orchard of ``tests/test_mapping.py`` with a heading
drift of 0.1 deg/m (14 true loops) the map kept 0.15 m of the odometry's 0.32 m ATE; with the
rotation sigma at 0.5, 0.026 m. So, with ``odom_rot_sigma_from_loops``, the loops the second
pass kept as inliers (weight at least ``OUTLIER_WEIGHT``) measure the odometry's heading drift:
each loop's yaw against the odometry's relative rotation between its keyposes, per metre of
path between them; their median, matched by a random walk over ``ROT_SIGMA_LENGTH_M`` (25 m,
about a row), is the sigma (:meth:`PoseGraph.rot_sigma_from_loops`). Where it is larger than the
configured one, a third pass solves with it, without the second pass's outliers: a looser
odometry would let a false loop pull again (on the scene of ``tests/test_pose_graph.py`` with
10 % false loops, kept in, at a sigma of 1.0: ATE 0.35 m against 0.08 m). A smaller measurement
leaves the configured sigma, so an odometry that holds its heading is solved as before.
While mapping, iSAM2 keeps the configured sigma: the loops that arrive first would measure it
over a few revisits, and a false one among them would have more pull online, where Huber
cannot reject it.

Spreading to scans
------------------
:func:`spread_corrections` gives every scan an optimised pose: the map-frame corrections
``C_k = optimized_k @ inv(odom_k)`` of the two keyposes around the scan (by path length) are
interpolated (translation linearly, rotation by slerp) and applied to the scan's odometry pose,
so the trajectory has no jumps at sub-map borders.
"""

from __future__ import annotations

import operator
from pathlib import Path
from typing import Literal, NamedTuple

import gtsam
import numpy as np
from pydantic import Field

from pr_model.atomic import atomic_write_text
from slam_pr.config_io import StrictModel
from slam_pr.geometry import fit_yaw_translation, invert, matrix_to_quat, spread

Kernel = Literal["cauchy", "huber", "none"]
#: A loop whose robust weight ends below this (with Cauchy of width 3: a residual over 9 sigmas)
#: is one the back-end treated as an outlier (:meth:`PoseGraph.loop_weights`).
OUTLIER_WEIGHT = 0.1
#: Inlier loops needed before the odometry's rotation sigma is measured from them
#: (:meth:`PoseGraph.rot_sigma_from_loops`).
ROT_SIGMA_MIN_LOOPS = 3
#: The path over which a heading drift measured by the loops (deg/m) is matched by the random
#: walk of the odometry's rotation sigma (deg per sqrt(m)): about a row.
ROT_SIGMA_LENGTH_M = 25.0
#: GTSAM key of the ENU alignment ``T_enu_map``; keyposes use the integer keys 0..K-1.
ALIGN_KEY = gtsam.symbol("a", 0)


class GraphParams(StrictModel):
    """Noise models, robust kernels and solver settings of the pose graph."""

    odom_rot_sigma_deg_per_sqrt_m: float = Field(
        0.1, ge=0.0, le=10.0, description="odometry rotation sigma, deg per sqrt(m) travelled between keyposes"
    )
    odom_rot_sigma_from_loops: bool = Field(
        True, description="raise odom_rot_sigma_deg_per_sqrt_m to the heading drift the accepted loops measure "
                          "against the odometry (never lower it); see the module docstring",
    )
    odom_rot_sigma_floor_deg: float = Field(
        0.05, gt=0.0, le=10.0, description="odometry rotation sigma at least this, deg (keyposes close together)"
    )
    odom_trans_sigma_frac: float = Field(
        0.02, ge=0.0, le=1.0, description="odometry translation sigma per metre travelled, m/m (0.02 = 2 cm per m)"
    )
    odom_trans_sigma_floor_m: float = Field(
        0.01, gt=0.0, le=10.0, description="odometry translation sigma at least this, m"
    )
    odom_gap_rot_sigma_deg_per_s: float = Field(
        2.0, ge=0.0, le=90.0, description="extra odometry rotation sigma per second of missing scans, deg/s"
    )
    odom_gap_trans_sigma_m_per_s: float = Field(
        0.5, ge=0.0, le=10.0, description="extra odometry translation sigma per second of missing scans, m/s"
    )
    prior_rot_sigma_deg: float = Field(
        0.01, gt=0.0, le=10.0, description="prior on the first keypose: rotation sigma, deg"
    )
    prior_trans_sigma_m: float = Field(
        0.001, gt=0.0, le=10.0, description="prior on the first keypose: translation sigma, m"
    )
    loop_kernel: Kernel = Field(
        "cauchy", description="robust M-estimator on the whitened loop error in the final pass (none = least squares)"
    )
    online_kernel: Kernel = Field(
        "huber", description="convex M-estimator on loops while mapping and in the first final pass"
    )
    online_kernel_width: float = Field(
        1.345, gt=0.0, le=100.0, description="online kernel width, whitened units"
    )
    loop_kernel_width: float = Field(
        3.0, gt=0.0, le=100.0, description="loop kernel width, whitened units (Mahalanobis sigmas)"
    )
    gnss: bool = Field(False, description="use GNSS position fixes (add_gnss)")
    gnss_min_sigma_m: float = Field(
        0.05, gt=0.0, le=100.0, description="GNSS sigma floor, m: a fix is never trusted more than this"
    )
    gnss_kernel: Kernel = Field("huber", description="robust M-estimator on the whitened GNSS error")
    gnss_kernel_width: float = Field(1.345, gt=0.0, le=100.0, description="GNSS kernel width, whitened units")
    gnss_init_min_fixes: int = Field(
        3, ge=2, le=1000, description="fixes needed before the ENU alignment is initialised"
    )
    gnss_init_min_spread_m: float = Field(
        10.0, gt=0.0, le=10000.0, description="horizontal spread of those fixes from the first, m"
    )
    gnss_tilt_sigma_deg: float = Field(
        2.0, gt=0.0, le=180.0, description="prior sigma on roll and pitch of T_enu_map, deg (raise for a tilted LiDAR)"
    )
    isam2_relinearize_threshold: float = Field(
        0.01, gt=0.0, le=1.0, description="iSAM2 relinearises a variable whose update exceeds this (rad or m)"
    )
    isam2_extra_updates: int = Field(
        3, ge=0, le=50, description="extra iSAM2 iterations in update() when loops or GNSS fixes arrived"
    )
    lm_max_iterations: int = Field(100, ge=1, le=10000, description="Levenberg-Marquardt iterations in optimize()")


def _m_estimator(kernel: Kernel, width: float):
    if kernel == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(width)
    if kernel == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(width)
    return None


def _robust(kernel: Kernel, width: float, gaussian):
    m = _m_estimator(kernel, width)
    return gaussian if m is None else gtsam.noiseModel.Robust.Create(m, gaussian)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _checked_pose(pose: np.ndarray, what: str) -> gtsam.Pose3:
    """A 4x4 rigid transform as a Pose3, its rotation projected onto SO(3); ValueError if not one."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 pose, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: pose has NaN or infinite entries")
    r = p[:3, :3]
    if not np.allclose(p[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9) or not np.allclose(r.T @ r, np.eye(3), atol=1e-5):
        raise ValueError(f"{what}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    if np.linalg.det(r) < 0:
        raise ValueError(f"{what}: rotation is a reflection (determinant < 0)")
    u, _, vt = np.linalg.svd(r)
    return gtsam.Pose3(gtsam.Rot3(u @ vt), p[:3, 3])


def _checked_psd(matrix: np.ndarray, dim: int, what: str) -> np.ndarray:
    """Symmetric PSD (dim, dim) matrix with its tiny eigenvalues raised; ValueError otherwise."""
    a = np.asarray(matrix, dtype=np.float64)
    if a.shape != (dim, dim):
        raise ValueError(f"{what}: expected a {dim}x{dim} matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: matrix has NaN or infinite entries")
    scale = np.abs(a).max()
    if scale == 0.0:
        raise ValueError(f"{what}: matrix is zero")
    if np.abs(a - a.T).max() > 1e-6 * scale:
        raise ValueError(f"{what}: matrix is not symmetric")
    a = 0.5 * (a + a.T)
    w, v = np.linalg.eigh(a)
    if w[0] < -1e-9 * w[-1] or w[-1] <= 0.0:
        raise ValueError(f"{what}: matrix is not positive semi-definite (smallest eigenvalue {w[0]:.3g})")
    # Raise near-zero eigenvalues (unobservable directions, e.g. along a row) to a condition number
    # of 1e9, so GTSAM's Cholesky factorisation succeeds; they still carry no practical weight.
    w = np.maximum(w, 1e-9 * w[-1])
    return (v * w) @ v.T


def gnss_position_factor(
    align_key: int, pose_key: int, enu: np.ndarray, antenna: np.ndarray, noise
) -> gtsam.CustomFactor:
    """Factor on ``(T_enu_map, x_i)`` with error ``T_enu_map @ x_i @ antenna - enu`` (metres);
    ``antenna``: the antenna's position at the fix's stamp in the keypose's frame.

    Jacobians (right perturbations ``x @ Exp([w, v])``, as GTSAM retracts Pose3): for the antenna
    in the map frame ``p = R_x l + t_x`` (``l`` the antenna), ``dp/dw = -R_x [l]x`` and ``dp/dv = R_x``; for
    ``q = R_a p + t_a``, ``dq/dw_a = -R_a [p]x``, ``dq/dv_a = R_a`` and ``dq/dx = R_a dp/dx``.
    """
    enu = np.asarray(enu, dtype=np.float64).copy()
    antenna = np.asarray(antenna, dtype=np.float64).copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        a = values.atPose3(this.keys()[0])
        x = values.atPose3(this.keys()[1])
        ra, rx = a.rotation().matrix(), x.rotation().matrix()
        p = rx @ antenna + x.translation()
        if jacobians is not None:
            jacobians[0] = np.hstack([-ra @ _skew(p), ra])
            jacobians[1] = ra @ np.hstack([-rx @ _skew(antenna), rx])
        return ra @ p + a.translation() - enu

    return gtsam.CustomFactor(noise, [align_key, pose_key], error)


class _Loop(NamedTuple):
    i: int
    j: int
    measured: gtsam.Pose3  # T_i_j
    gaussian: object  # its Gaussian noise model
    final: gtsam.BetweenFactorPose3  # with the final kernel (the online one is in the graph)


class PoseGraph:
    """Keyposes, odometry, loop and GNSS factors; incremental (iSAM2) and batch (LM) solving.

    Loops are numbered in the order of :meth:`add_loop` calls, for :meth:`loop_weights`.
    """

    def __init__(self, params: GraphParams | None = None, lever_arm: np.ndarray | tuple = (0.0, 0.0, 0.0)) -> None:
        """``lever_arm``: the GNSS antenna's position in the keypose (LiDAR) frame, m."""
        self.params = params if params is not None else GraphParams()
        self.lever_arm = np.asarray(lever_arm, dtype=np.float64).reshape(3).copy()
        self._graph = gtsam.NonlinearFactorGraph()  # every factor, loops with the online kernel
        self._others: list = []  # the prior, GNSS and alignment factors: their noise never changes
        # The odometry's rotation sigma in use: the configured one, or what the loops measure.
        self._rot_sigma = self.params.odom_rot_sigma_deg_per_sqrt_m
        self._rot_sigma_loops = 0  # loops that measurement came from (0: the configured value)
        self._estimate = gtsam.Values()  # current estimate of every variable
        self._new_graph = gtsam.NonlinearFactorGraph()  # factors not yet given to iSAM2
        self._new_values = gtsam.Values()
        self._new_corrections = False  # loops or GNSS among the new factors
        self._isam: gtsam.ISAM2 | None = None  # None: (re)build from the whole graph on update()
        self._odom: list[gtsam.Pose3] = []
        self._path = [0.0]  # metres between consecutive keyposes, summed: the path length at each
        self._odometry: list[tuple[gtsam.Pose3, float, float, float, float]] = []  # delta, distance, gap_s, jump_m, jump_deg
        self._loops: list[_Loop] = []
        self._gnss_buffer: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # key, enu, cov, antenna
        self._num_gnss = 0
        self._aligned = False

    # -- building ----------------------------------------------------------------------------

    @property
    def num_keyposes(self) -> int:
        return len(self._odom)

    @property
    def num_loops(self) -> int:
        return len(self._loops)

    @property
    def num_gnss(self) -> int:
        """GNSS fixes in the graph (buffered ones, before the alignment exists, not counted)."""
        return self._num_gnss

    def _add(self, factor, corrections: bool = False, other: bool = False) -> None:
        self._graph.add(factor)
        if other:
            self._others.append(factor)
        self._new_graph.add(factor)
        self._new_corrections |= corrections

    def _insert(self, key: int, value: gtsam.Pose3) -> None:
        self._estimate.insert(key, value)
        self._new_values.insert(key, value)

    def _node(self, index, what: str) -> int:
        try:
            k = operator.index(index)
        except TypeError:
            raise ValueError(f"{what}: keypose index must be an integer, got {index!r}") from None
        if not 0 <= k < self.num_keyposes:
            raise ValueError(f"{what}: keypose {k} does not exist (have {self.num_keyposes})")
        return k

    def _odometry_factor(self, k: int) -> gtsam.BetweenFactorPose3:
        """The odometry factor from keypose ``k`` to ``k + 1``, with the rotation sigma in use."""
        delta, distance, gap_s, jump_m, jump_deg = self._odometry[k]
        return gtsam.BetweenFactorPose3(k, k + 1, delta, self._odometry_noise(distance, gap_s, jump_m, jump_deg))

    def _odometry_factors(self) -> list[gtsam.BetweenFactorPose3]:
        """Every odometry factor, in keypose order, with the rotation sigma in use."""
        return [self._odometry_factor(k) for k in range(len(self._odometry))]

    def _odometry_noise(self, distance: float, gap_s: float, jump_m: float, jump_deg: float):
        p = self.params
        rot = np.radians(np.linalg.norm([max(p.odom_rot_sigma_floor_deg, self._rot_sigma * np.sqrt(distance)),
                                         p.odom_gap_rot_sigma_deg_per_s * gap_s, jump_deg]))
        trans = np.linalg.norm([max(p.odom_trans_sigma_floor_m, p.odom_trans_sigma_frac * distance),
                                p.odom_gap_trans_sigma_m_per_s * gap_s, jump_m])
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([rot, rot, rot, trans, trans, trans]))

    def add_keypose(self, odom_pose: np.ndarray, gap_s: float = 0.0, jump_m: float = 0.0, jump_deg: float = 0.0) -> int:
        """Add the next keypose from its odometry pose ``T_map_k`` (4x4); return its index.
        Since the previous keypose, ``gap_s`` seconds of scans were missing and the odometry
        jumped by ``jump_m`` metres and ``jump_deg`` degrees; both loosen the odometry factor."""
        for name, value in (("gap_s", gap_s), ("jump_m", jump_m), ("jump_deg", jump_deg)):
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        k = self.num_keyposes
        pose = _checked_pose(odom_pose, f"keypose {k} odometry")
        if k == 0:
            p = self.params
            sigmas = np.r_[np.full(3, np.radians(p.prior_rot_sigma_deg)), np.full(3, p.prior_trans_sigma_m)]
            self._add(gtsam.PriorFactorPose3(0, pose, gtsam.noiseModel.Diagonal.Sigmas(sigmas)), other=True)
            initial = pose
        else:
            delta = self._odom[-1].between(pose)
            distance = float(np.linalg.norm(delta.translation()))
            self._odometry.append((delta, distance, float(gap_s), float(jump_m), float(jump_deg)))
            self._path.append(self._path[-1] + distance)
            self._add(self._odometry_factor(k - 1))
            initial = self._estimate.atPose3(k - 1).compose(delta)
        self._odom.append(pose)
        self._insert(k, initial)
        return k

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Add a loop: ``T_i_j`` (4x4) is keypose ``j``'s pose in keypose ``i``'s frame;
        ``information`` (6x6) is ordered rotation first, then translation."""
        what = f"loop {i}-{j}"
        i, j = self._node(i, what), self._node(j, what)
        if i == j:
            raise ValueError(f"{what}: a loop needs two different keyposes")
        measured = _checked_pose(T_i_j, f"{what} relative pose")
        gaussian = gtsam.noiseModel.Gaussian.Information(_checked_psd(information, 6, f"{what} information"))
        online = gtsam.BetweenFactorPose3(i, j, measured, _robust(self.params.online_kernel,
                                                                 self.params.online_kernel_width, gaussian))
        self._add(online, corrections=True)
        final = _robust(self.params.loop_kernel, self.params.loop_kernel_width, gaussian)
        factor = gtsam.BetweenFactorPose3(i, j, measured, final)
        self._loops.append(_Loop(i, j, measured, gaussian, factor))

    # -- the odometry's rotation sigma, from the loops ------------------------------------------

    @property
    def odom_rot_sigma_deg_per_sqrt_m(self) -> float:
        """The odometry rotation sigma in use (deg per sqrt(m)): the configured one, or the larger
        one the loops measured (:meth:`rot_sigma_from_loops`)."""
        return self._rot_sigma

    @property
    def rot_sigma_loops(self) -> int:
        """How many loops the rotation sigma in use was measured from (0: it is the configured one)."""
        return self._rot_sigma_loops

    def rot_sigma_from_loops(self, use: np.ndarray | None = None) -> tuple[float | None, int]:
        """The odometry's rotation sigma (deg per sqrt(m)) that the loops (those ``use`` selects,
        (L,) bool; default all) measure, and how many loops it comes from; None with fewer than
        ``ROT_SIGMA_MIN_LOOPS`` of them.

        A loop ``i-j`` says how far the odometry's heading drifted between its keyposes: the yaw
        between the odometry's relative rotation and the loop's (about keypose ``i``'s z), whose
        square is the heading random walk ``sigma^2 d`` over the ``d`` metres between them. Yaw
        only: roll and pitch stay tied to the ground. Each loop gives ``(yaw^2 - variance) / d``,
        ``variance`` being what gaps in the scans add to the odometry's factors on the way; the
        median of those, over the median of a chi-square of one degree of freedom, is
        ``sigma^2``. The loop's own error counts as drift: the yaw sigmas loops claim are
        cautious (2-2.7 degrees where the tests' orchard loops are 0.02-0.07 degrees off, so
        subtracting them would hide a drift of 0.05 deg/m), and a loop 0.5 degrees off over
        100 m adds only 0.05 deg per sqrt(m). Jumps do not count either:
        a turn taken for a jump would claim all of a loop's angle (the tests' 5 Hz orchard flags
        one of 5.6 degrees), while a real jump counted as drift only loosens the odometry. This
        uses the odometry and the loops only, not the solution."""
        p = self.params
        extra = np.cumsum([0.0] + [np.radians(p.odom_gap_rot_sigma_deg_per_s * gap) ** 2 for _, _, gap, _, _ in self._odometry])
        values = []
        for loop, used in zip(self._loops, np.ones(len(self._loops), bool) if use is None else use):
            if not used:
                continue
            a, b = sorted((loop.i, loop.j))
            d = self._path[b] - self._path[a]
            if d <= 0.0:
                continue
            odometry = self._odom[loop.i].between(self._odom[loop.j]).rotation()
            yaw = gtsam.Rot3.Logmap(odometry.between(loop.measured.rotation()))[2]
            variance = extra[b] - extra[a]
            values.append(np.sqrt(max(yaw**2 - variance, 0.0)) / d)
        if len(values) < ROT_SIGMA_MIN_LOOPS:
            return None, len(values)
        return float(np.degrees(np.median(values) * np.sqrt(ROT_SIGMA_LENGTH_M))), len(values)

    def add_gnss(self, i: int, enu: np.ndarray, covariance: np.ndarray, motion: np.ndarray | None = None) -> None:
        """Add a GNSS fix of keypose ``i``: antenna position ``enu`` (3,) in metres with its 3x3
        covariance (m^2). ``motion``: the (4, 4) pose of the sensor at the fix's stamp in the
        keypose's frame (the odometry's motion between the two stamps; None: the same instant).
        Buffered until the ENU alignment can be initialised (module docstring)."""
        what = f"GNSS fix of keypose {i}"
        if not self.params.gnss:
            raise ValueError(f"{what}: GNSS is off (GraphParams.gnss=False)")
        i = self._node(i, what)
        enu = np.asarray(enu, dtype=np.float64)
        if enu.shape != (3,) or not np.all(np.isfinite(enu)):
            raise ValueError(f"{what}: position must be 3 finite numbers, got {enu!r}")
        cov = _checked_psd(covariance, 3, f"{what} covariance")
        w, v = np.linalg.eigh(cov)
        cov = (v * np.maximum(w, self.params.gnss_min_sigma_m**2)) @ v.T
        antenna = self.lever_arm if motion is None else motion[:3, :3] @ self.lever_arm + motion[:3, 3]
        self._gnss_buffer.append((i, enu, cov, antenna))
        if not self._aligned:
            self._try_align()
        if self._aligned:
            for fix in self._gnss_buffer:
                self._add_gnss_factor(*fix)
            self._gnss_buffer.clear()

    def _add_gnss_factor(self, i: int, enu: np.ndarray, cov: np.ndarray, antenna: np.ndarray) -> None:
        p = self.params
        noise = _robust(p.gnss_kernel, p.gnss_kernel_width, gtsam.noiseModel.Gaussian.Covariance(cov))
        self._add(gnss_position_factor(ALIGN_KEY, i, enu, antenna, noise), corrections=True, other=True)
        self._num_gnss += 1

    def _try_align(self) -> None:
        """Initialise T_enu_map by a yaw + translation fit once the buffered fixes suffice."""
        p = self.params
        enu = np.array([f[1] for f in self._gnss_buffer])
        if len(enu) < p.gnss_init_min_fixes:
            return
        if spread(enu[:, :2]) < p.gnss_init_min_spread_m:
            return
        src = np.array([self._estimate.atPose3(f[0]).transformFrom(f[3]) for f in self._gnss_buffer])
        r, _ = fit_yaw_translation(src[:, :2], enu[:, :2])
        rot = gtsam.Rot3.Yaw(float(np.arctan2(r[1, 0], r[0, 0])))
        align = gtsam.Pose3(rot, enu.mean(0) - rot.matrix() @ src.mean(0))
        tilt = np.radians(p.gnss_tilt_sigma_deg)
        sigmas = np.array([tilt, tilt, 1e3, 1e6, 1e6, 1e6])  # roll, pitch; yaw and translation free
        self._insert(ALIGN_KEY, align)
        self._add(gtsam.PriorFactorPose3(ALIGN_KEY, align, gtsam.noiseModel.Diagonal.Sigmas(sigmas)), other=True)
        self._aligned = True

    # -- solving -----------------------------------------------------------------------------

    def update(self) -> None:
        """Incremental iSAM2 step with the factors and keyposes added since the last call."""
        if self._isam is None:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(self.params.isam2_relinearize_threshold)
            params.relinearizeSkip = 1
            self._isam = gtsam.ISAM2(params)
            self._isam.update(self._graph, self._estimate)
        else:
            self._isam.update(self._new_graph, self._new_values)
        if self._new_corrections:
            for _ in range(self.params.isam2_extra_updates):
                self._isam.update()
        self._estimate = self._isam.calculateEstimate()
        self._clear_new()

    def optimize(self) -> np.ndarray:
        """Batch Levenberg-Marquardt over the whole graph from the current estimate, first with
        the online kernel on loops, then with the final one, then with the odometry's rotation
        sigma the inlier loops measure where it is larger (module docstring); returns the
        (K, 4, 4) optimised keyposes, which :meth:`poses` returns from now on."""
        if self.num_keyposes == 0:
            raise ValueError("optimize: the graph has no keyposes")
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.params.lm_max_iterations)
        self._estimate = gtsam.LevenbergMarquardtOptimizer(self._graph, self._estimate, params).optimize()
        if self._loops:
            final = self._final_graph(np.ones(len(self._loops), dtype=bool))
            self._estimate = gtsam.LevenbergMarquardtOptimizer(final, self._estimate, params).optimize()
            self._graph = final  # converged: later iSAM2 updates keep the final kernel on these loops
            if self.params.odom_rot_sigma_from_loops:
                self._recalibrate(params)
        self._isam = None  # a later update() restarts iSAM2 from this solution
        self._clear_new()
        return self.poses()

    def _recalibrate(self, params: gtsam.LevenbergMarquardtParams) -> None:
        """The third pass of :meth:`optimize`: where the inlier loops of the second measure a
        larger odometry rotation sigma than the configured one, solve again with it and without
        the outliers (module docstring)."""
        inliers = self.loop_weights() >= OUTLIER_WEIGHT
        measured, n = self.rot_sigma_from_loops(inliers)
        if measured is None or measured <= self.params.odom_rot_sigma_deg_per_sqrt_m:
            return
        self._rot_sigma, self._rot_sigma_loops = measured, n
        final = self._final_graph(inliers)
        self._estimate = gtsam.LevenbergMarquardtOptimizer(final, self._estimate, params).optimize()
        self._graph = final

    def _final_graph(self, loops: np.ndarray) -> gtsam.NonlinearFactorGraph:
        """The prior, GNSS and alignment factors, the odometry with the rotation sigma in use, and
        the loops that ``loops`` (L,) bool selects, with the final kernel."""
        graph = gtsam.NonlinearFactorGraph()
        for factor in self._others + self._odometry_factors():
            graph.add(factor)
        for loop, keep in zip(self._loops, loops):
            if keep:
                graph.add(loop.final)
        return graph

    def _clear_new(self) -> None:
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_corrections = False

    # -- results -----------------------------------------------------------------------------

    def poses(self) -> np.ndarray:
        """(K, 4, 4) current keypose estimates ``T_map_k``."""
        return np.array([self._estimate.atPose3(k).matrix() for k in range(self.num_keyposes)]).reshape(-1, 4, 4)

    def gnss_alignment(self) -> np.ndarray | None:
        """Current estimate of ``T_enu_map`` (4x4), or None before it is initialised."""
        return self._estimate.atPose3(ALIGN_KEY).matrix() if self._aligned else None

    def loop_residuals(self) -> np.ndarray:
        """(L,) whitened (Mahalanobis) error norm of each loop at the current estimate."""
        return np.array([np.sqrt(loop.gaussian.squaredMahalanobisDistance(loop.final.unwhitenedError(self._estimate)))
                         for loop in self._loops])

    def loop_weights(self) -> np.ndarray:
        """(L,) robust weight in [0, 1] of each loop at the current estimate (all 1 without a
        kernel). With Cauchy of width 3 a consistent loop has about 0.6 (residual ~2.4), so a
        weight under ``OUTLIER_WEIGHT`` (0.1: residual over 9) marks a loop the back-end treated
        as an outlier."""
        m = _m_estimator(self.params.loop_kernel, self.params.loop_kernel_width)
        r = self.loop_residuals()
        return np.ones_like(r) if m is None else np.array([m.weight(x) for x in r])

    def write_g2o(self, path: str | Path) -> None:
        """Write keyposes and odometry and loop edges as a g2o file (``VERTEX_SE3:QUAT``,
        ``EDGE_SE3:QUAT``), atomically and at full precision (``gtsam.writeG2o`` keeps only six
        significant digits). Edges carry their Gaussian information, reordered to g2o's
        translation-first order; robust kernels, the prior, GNSS factors and the ENU alignment
        have no g2o form and are left out. ``gtsam.readG2o(path, True)`` reads it back."""
        lines = []
        for k in range(self.num_keyposes):
            lines.append(f"VERTEX_SE3:QUAT {k} {_g2o_pose(self._estimate.atPose3(k))}")
        order = [3, 4, 5, 0, 1, 2]  # GTSAM rotation-first -> g2o translation-first
        upper = np.triu_indices(6)
        odometry = [(k, k + 1, f.measured(), f.noiseModel()) for k, f in enumerate(self._odometry_factors())]
        for i, j, measured, gaussian in odometry + [(x.i, x.j, x.measured, x.gaussian) for x in self._loops]:
            info = gaussian.information()[np.ix_(order, order)][upper]
            lines.append(f"EDGE_SE3:QUAT {i} {j} {_g2o_pose(measured)} " + " ".join(f"{v:.17g}" for v in info))
        atomic_write_text(path, "\n".join(lines) + "\n")


def _g2o_pose(pose: gtsam.Pose3) -> str:
    """``x y z qx qy qz qw`` at full precision."""
    q = matrix_to_quat(pose.rotation().matrix())
    return " ".join(f"{v:.17g}" for v in np.r_[pose.translation(), q])


def _so3_log(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors (angle in [0, pi])."""
    q = matrix_to_quat(r)  # w >= 0
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:])
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(s > 1e-12, angle / s, 2.0)  # small angles: angle / s -> 2 / w = 2
    return q[..., :3] * scale


def _so3_exp(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) rotations (Rodrigues)."""
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(t) / t)
    b = np.where(small, 0.5, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + a * k + b * (k @ k)


def spread_corrections(
    scan_odom_poses: np.ndarray,
    scan_keypose: np.ndarray,
    keypose_odom: np.ndarray,
    keypose_optimized: np.ndarray,
) -> np.ndarray:
    """Optimised poses (N, 4, 4) of time-ordered scans from their odometry poses (N, 4, 4).

    ``scan_keypose`` (N,) is the keypose (sub-map) index of each scan. Each keypose sits on the
    path at the path length of its nearest own scan. A scan between keyposes ``k`` and ``k+1``
    (by path length) gets the correction ``C = optimized @ inv(odom)`` interpolated from ``C_k``
    toward ``C_{k+1}`` by its fraction of the path between them (translation linearly, rotation
    by slerp); scans before the first or after the last keypose take its correction. The result
    is ``C @ scan_odom``: a scan at a keypose gets exactly that keypose's optimised pose.
    """
    scans = np.asarray(scan_odom_poses, dtype=np.float64)
    owner = np.asarray(scan_keypose)
    odom = np.asarray(keypose_odom, dtype=np.float64)
    opt = np.asarray(keypose_optimized, dtype=np.float64)
    if scans.ndim != 3 or scans.shape[1:] != (4, 4) or len(scans) == 0:
        raise ValueError(f"scan poses must be (N, 4, 4) with N > 0, got {scans.shape}")
    if odom.ndim != 3 or odom.shape[1:] != (4, 4) or len(odom) == 0 or opt.shape != odom.shape:
        raise ValueError(f"keypose poses must be two (K, 4, 4) arrays, got {odom.shape} and {opt.shape}")
    if owner.shape != (len(scans),) or not np.issubdtype(owner.dtype, np.integer):
        raise ValueError(f"scan_keypose must be ({len(scans)},) integers, got {owner.shape} {owner.dtype}")
    k_count = len(odom)
    if owner.min() < 0 or owner.max() >= k_count:
        raise ValueError(f"scan_keypose has indices outside 0..{k_count - 1}")
    if not (np.all(np.isfinite(scans)) and np.all(np.isfinite(odom)) and np.all(np.isfinite(opt))):
        raise ValueError("poses have NaN or infinite entries")

    pos = scans[:, :3, 3]
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    dist = np.linalg.norm(pos - odom[owner, :3, 3], axis=1)
    order = np.lexsort((dist, owner))  # by keypose, then by distance to it
    keys, first = np.unique(owner[order], return_index=True)
    if len(keys) != k_count:
        missing = sorted(set(range(k_count)) - set(keys.tolist()))
        raise ValueError(f"keyposes without scans: {missing[:10]}")
    key_arc = arc[order[first]]
    if np.any(np.diff(key_arc) < 0):
        raise ValueError("keyposes are not in path order of their scans")

    corr = opt @ invert(odom)  # (K, 4, 4) map-frame corrections
    seg = np.clip(np.searchsorted(key_arc, arc, side="right") - 1, 0, max(k_count - 2, 0))
    if k_count == 1:
        frac = np.zeros(len(scans))
        nxt = seg
    else:
        nxt = seg + 1
        span = key_arc[nxt] - key_arc[seg]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.clip(np.where(span > 0, (arc - key_arc[seg]) / span, 0.0), 0.0, 1.0)
    rot = corr[:, :3, :3]
    rel = _so3_log(np.swapaxes(rot[:-1], 1, 2) @ rot[1:]) if k_count > 1 else np.zeros((1, 3))  # per interval
    c = np.zeros_like(scans)
    c[:, :3, :3] = rot[seg] @ _so3_exp(frac[:, None] * rel[seg])
    c[:, :3, 3] = (1.0 - frac[:, None]) * corr[seg, :3, 3] + frac[:, None] * corr[nxt, :3, 3]
    c[:, 3, 3] = 1.0
    return c @ scans
