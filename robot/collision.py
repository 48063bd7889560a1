"""The collision envelope: self-collision and table distances, and the servo step that keeps them.

The arm's collision geometry is the primitives the viewer draws (``robot.model.build_visuals``):
a cylinder for the base, a capsule per link between consecutive joint origins, a cube at the
effector; for the Gen3 built from the published kinematics (gen3_kinematics.md), no mesh. The
table is a half-space below a plane given in the base frame. Distances come from Pinocchio's
collision module (coal): ``updateGeometryPlacements`` + ``computeDistances`` over the pairs:

- self pairs: links at least two joints apart, except those closer than
  ``EnvelopeConfig.home_exclusion_m`` at the home pose (primitives that overlap where the real
  links do not, like MoveIt Setup Assistant's "default" disabled pairs: on the Gen3 the two
  pairs across the spherical wrist, 2.6 cm apart at every pose);
- table pairs: every link but the base, against the table.

:meth:`CollisionEnvelope.limit` is MoveIt Servo's collision check as a directional step: for a
pair closer than ``slow_distance_m`` (2 cm: where MoveIt Servo starts slowing near the scene;
it starts at 1 cm near itself) the part of the joint motion that closes
it (its component along the distance's gradient in joint space) is scaled by
``(d - stop) / (slow - stop)``: 1 at 2 cm, 0 at ``stop_distance_m`` (1 cm), reversed below it (so
a step that lands inside is pushed out); the rest of the motion keeps its speed, so the arm
slides along the table or past itself instead of locking up there. The gradient is
``n^T (J_b(p_b) - J_a(p_a))``: the contact normal and the point Jacobians of the two witness
points.

Cost: no pair's distance can change by more than ``R * |dq|_1 * dt`` in a step (``R``: a bound on
the distance from any joint axis to the geometry), so each pair's distance is computed again
only when the motion since its last computation could have brought it to ``slow_distance_m``;
far from everything a step costs one sum over the joints, near something the pairs near it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import sub
from typing import NamedTuple

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from robot.errors import InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class EnvelopeConfig:
    """Parameters of :class:`CollisionEnvelope`.

    Attributes:
        slow_distance_m: below this distance a closing motion is slowed (MoveIt Servo: 2 cm).
        stop_distance_m: at this distance a closing motion stops (MoveIt Servo: 1 cm).
        table_normal: the table's upward normal in the base frame (None: no table).
        table_offset_m: the table plane is ``table_normal . p = table_offset_m`` (base frame,
            metres); the table is the half-space below it.
        home_exclusion_m: self pairs closer than this at the home pose are not checked.
    """

    slow_distance_m: float = 0.02
    stop_distance_m: float = 0.01
    table_normal: tuple[float, float, float] | None = None
    table_offset_m: float = 0.0
    home_exclusion_m: float = 0.03

    def __post_init__(self) -> None:
        slow, stop = self.slow_distance_m, self.stop_distance_m
        if not (math.isfinite(slow) and math.isfinite(stop) and 0.0 < stop < slow):
            raise InvalidServoConfig(
                f"EnvelopeConfig needs 0 < stop_distance_m < slow_distance_m, got {stop}, {slow}"
            )
        if not (math.isfinite(self.home_exclusion_m) and self.home_exclusion_m >= 0.0):
            raise InvalidServoConfig("EnvelopeConfig.home_exclusion_m must be >= 0")
        if self.table_normal is not None:
            n = np.asarray(self.table_normal, dtype=float)
            if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
                raise InvalidServoConfig(f"EnvelopeConfig.table_normal {self.table_normal}")
            if not math.isfinite(self.table_offset_m):
                raise InvalidServoConfig("EnvelopeConfig.table_offset_m must be finite")

    @staticmethod
    def with_table(T_world_base: pin.SE3, table_z_world_m: float, **kw: float) -> EnvelopeConfig:
        """The envelope with a horizontal table at world height ``table_z_world_m`` (m), for a
        base at ``T_world_base``: the plane in the base frame."""
        n = T_world_base.rotation.T.dot(np.array([0.0, 0.0, 1.0]))
        offset = float(table_z_world_m - T_world_base.translation[2])
        return EnvelopeConfig(
            table_normal=(float(n[0]), float(n[1]), float(n[2])), table_offset_m=offset, **kw
        )


class PairDistance(NamedTuple):
    """One checked pair at one configuration.

    Attributes:
        first: name of the first geometry.
        second: name of the second geometry (``"table"`` for the table).
        distance_m: signed distance, m (negative: overlapping).
    """

    first: str
    second: str
    distance_m: float


TABLE = "table"


class CollisionEnvelope:
    """The arm's collision geometry and pairs, and the servo step that keeps them apart.

    Holds its own Pinocchio and geometry data (one envelope per servo, one servo per thread).

    Args:
        robot: the arm.
        config: distances and the table; defaults to ``EnvelopeConfig()`` (no table).
    """

    def __init__(self, robot: RobotModel, config: EnvelopeConfig | None = None) -> None:
        self.robot = robot
        self.config = cfg = config if config is not None else EnvelopeConfig()
        self._model = robot.model
        self._data = robot.new_data()
        # distances()'s own data (a query is not the servo step's business).
        self._query: tuple[pin.Data, pin.GeometryData, int] | None = None
        self.geometry = _geometry(robot)
        if cfg.table_normal is not None:
            n = np.asarray(cfg.table_normal, dtype=float)
            n /= np.linalg.norm(n)
            table = pin.GeometryObject(
                TABLE, 0, pin.SE3.Identity(), coal.Halfspace(n, float(cfg.table_offset_m))
            )
            self.geometry.addGeometryObject(table)
        self._add_pairs()
        self._geom_data = self.geometry.createData()
        self._slow = float(cfg.slow_distance_m)
        self._stop = float(cfg.stop_distance_m)
        self._lever = _lever(robot)
        objects = self.geometry.geometryObjects
        self._pairs = [
            (p.first, p.second, objects[p.first].parentJoint, objects[p.second].parentJoint)
            for p in self.geometry.collisionPairs
        ]
        # The bound's bookkeeping: ``_path`` is lever * (sum over steps of |q - q_prev|_1),
        # an upper bound on how much any pair's distance can have changed; pair k is checked
        # again when _path reaches _due[k] (its distance - slow, added at its last check).
        self._q_prev: list[float] | None = None
        self._path = 0.0
        self._due = [0.0] * len(self._pairs)
        self._next_due = 0.0
        self.checks = 0  # steps that computed a distance
        self.pair_checks = 0  # pair distances computed

    # --- geometry -------------------------------------------------------------------------
    def _add_pairs(self) -> None:
        gm = self.geometry
        objects = gm.geometryObjects
        names = [o.name for o in objects]
        links = [i for i, name in enumerate(names) if name != TABLE]
        candidates = [
            (a, b)
            for k, a in enumerate(links)
            for b in links[k + 1 :]
            if abs(objects[a].parentJoint - objects[b].parentJoint) >= 2
        ]
        for a, b in candidates:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        # Pairs that overlap or nearly touch at home are the primitives', not the arm's.
        home = self.distances(self.robot.q_home)
        gm.removeAllCollisionPairs()
        for (a, b), d in zip(candidates, home, strict=True):
            if d.distance_m >= self.config.home_exclusion_m:
                gm.addCollisionPair(pin.CollisionPair(a, b))
        if TABLE in names:
            table = names.index(TABLE)
            for a in links:
                if objects[a].parentJoint > 0:  # the base stands still
                    gm.addCollisionPair(pin.CollisionPair(a, table))

    def distances(self, q: Vector) -> list[PairDistance]:
        """Every checked pair's signed distance at ``q`` (rad), m."""
        gm = self.geometry
        if self._query is None or self._query[2] != len(gm.collisionPairs):
            self._query = (self.robot.new_data(), gm.createData(), len(gm.collisionPairs))
        data, gd, _ = self._query
        pin.computeDistances(self._model, data, gm, gd, np.asarray(q, dtype=np.float64))
        objects = gm.geometryObjects
        return [
            PairDistance(objects[p.first].name, objects[p.second].name, r.min_distance)
            for p, r in zip(gm.collisionPairs, gd.distanceResults, strict=True)
        ]

    def min_distance(self, q: Vector) -> float:
        """The smallest checked distance at ``q``, m (inf if no pair)."""
        return min((d.distance_m for d in self.distances(q)), default=math.inf)

    # --- the servo step -------------------------------------------------------------------
    def limit(self, q: Vector, dq: Vector) -> tuple[Vector, bool]:
        """Slow (or reverse) the part of ``dq`` that closes a pair nearer than the slow distance.

        Args:
            q: joint positions, rad.
            dq: joint velocities, rad/s.

        Returns:
            (joint velocities, whether they were changed: if not, ``dq`` itself).
        """
        ql = q.tolist()
        previous, self._q_prev = self._q_prev, ql
        if previous is not None:
            self._path += self._lever * sum(map(abs, map(sub, ql, previous)))
        if self._path < self._next_due:
            return dq, False  # no pair can be within the slow distance yet
        return self._check(q, dq)

    def _check(self, q: Vector, dq: Vector, every: bool = False) -> tuple[Vector, bool]:
        """Distances of the pairs due (``every``: all), then the correction of ``dq``."""
        model, data, gm, gd = self._model, self._data, self.geometry, self._geom_data
        self.checks += 1
        pin.computeJointJacobians(model, data, q)
        pin.updateGeometryPlacements(model, data, gm, gd)
        results = gd.distanceResults
        slow, stop, path, due = self._slow, self._stop, self._path, self._due
        near = []
        for k in range(len(due)):
            if every or due[k] <= path:
                d = pin.computeDistance(gm, gd, k).min_distance
                self.pair_checks += 1
                due[k] = path + (d - slow if d > slow else 0.0)
                if d < slow:
                    near.append((d, k))
        self._next_due = min(due, default=math.inf)
        if not near:
            return dq, False
        near.sort()
        out = dq.copy()
        grads = []
        for d, k in near:
            g = self._gradient(k, results[k])
            gg = float(g.dot(g))
            if gg < 1e-12:
                continue  # this distance does not depend on the joints
            s = max(-1.0, min(1.0, (d - stop) / (slow - stop)))
            rate = float(g.dot(out))
            if rate < 0.0:  # closing: scale that component by s
                out += ((s - 1.0) * rate / gg) * g
            grads.append((g, s, rate))
        # A later pair's correction may close an earlier one again: what is left of that is
        # removed by one uniform factor (no closing at all where s <= 0).
        factor = 1.0
        for g, s, rate0 in grads:
            rate = float(g.dot(out))
            allowed = min(0.0, s * rate0) if s > 0.0 else 0.0
            if rate < allowed - 1e-12:
                factor = min(factor, allowed / rate if rate < 0.0 else 1.0)
        if factor < 1.0:
            out *= max(0.0, factor)
        return out, True

    def _gradient(self, k: int, result: coal.DistanceResult) -> Vector:
        """d(distance)/dq of pair ``k``: n^T (J_b(p_b) - J_a(p_a)), n from a to b."""
        _, _, ja, jb = self._pairs[k]
        n = result.normal.tolist()
        g = self._point_gradient(jb, result.getNearestPoint2().tolist(), n)
        if ja > 0:
            g -= self._point_gradient(ja, result.getNearestPoint1().tolist(), n)
        return g

    def _point_gradient(self, joint: int, p: list[float], n: list[float]) -> Vector:
        """n . v_p per unit joint velocity, for the point ``p`` (base frame) moving with
        ``joint``'s body: v_p = v_O + w x p (WORLD Jacobian: the velocity of the body's point
        at the origin), so n . v_p = [n; p x n] . (J dq)."""
        if joint == 0:
            return np.zeros(self._model.nv)
        J = pin.getJointJacobian(self._model, self._data, joint, pin.WORLD)
        px, py, pz = p
        nx, ny, nz = n
        w = np.array([nx, ny, nz, py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx])
        result: Vector = w.dot(J)
        return result


def _geometry(robot: RobotModel) -> pin.GeometryModel:
    """Coal primitives matching the robot's visuals: base cylinder, link capsules, tool box."""
    gm = pin.GeometryModel()
    model = robot.model
    visuals = robot.visuals
    for i, v in enumerate(visuals):
        frame = model.frames[v.frame_id]
        ext = [float(e) for e in v.mesh.extents]
        placement = frame.placement * v.T_frame_mesh
        if i == 0:  # build_visuals: the base cylinder first
            geom: coal.CollisionGeometry = coal.Cylinder(ext[0] / 2.0, ext[2])
        elif i == len(visuals) - 1:  # ... and the tool cube last
            geom = coal.Box(*ext)
        else:  # a capsule along its z (or a sphere for a link of no length)
            radius = min(ext) / 2.0
            geom = coal.Capsule(radius, max(ext[2] - 2.0 * radius, 0.0))
        gm.addGeometryObject(
            pin.GeometryObject(f"{v.frame_name}", frame.parentJoint, v.frame_id, placement, geom)
        )
    return gm


def _lever(robot: RobotModel) -> float:
    """A bound on how far a geometry point moves per radian of any joint, m/rad: the chain's
    length from the first joint plus the largest geometry's half-diagonal."""
    model = robot.model
    chain = sum(
        float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, model.njoints)
    )
    ee = float(np.linalg.norm(model.frames[robot.ee_frame_id].placement.translation))
    extent = max(float(np.linalg.norm(v.mesh.extents)) / 2.0 for v in robot.visuals)
    return chain + ee + extent
