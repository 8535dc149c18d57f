"""Privileged drivers for data collection and as closed-loop references.

ExpertDriver reads the true state of every vehicle (and whether it is cooperative). It follows
the lane plan of the scenario (merge: ramp -> rightmost main lane; highway: one lane at a time
to the target lane):
- longitudinal: IDM on the tracked lane; on a lane that ends (the ramp), IDM towards a virtual
  stopped car before the end, so it waits there rather than run off the road;
- gap acceptance: it changes lane only when the front and rear gaps on the next lane exceed a
  minimum plus a time headway and both times-to-collision are long enough (a cooperative rear
  car, which yields, needs a shorter headway); meanwhile it adapts its speed to line up with
  the most reachable acceptable slot;
- lateral: pure pursuit on the tracked lane's centreline (inverted for highway-env's bicycle).
With ``interactive=False`` it is the non-interactive reference: it treats every car as
non-cooperative (no shorter rear headway, no preference for a cooperative car's slot), i.e. it
plans as if nobody reacted to it. The SR gap between the two bounds what an interactive planner
(f_I) can gain over a non-interactive one (f_NI) in this world.
LaneKeepingPolicy is the naive reference: keeps its start lane and speed, never merges.
CarelessMerger (the expert without gap acceptance) and CloseDriver (a tailgater that hugs the
lane's left edge) are data drivers beyond the paper: they take the SDV where the expert never
goes, for perception data (``DRIVERS``, ``data.synthetic.extra_train``).
"""

from __future__ import annotations

import numpy as np

from inmp.world.geometry import Polyline
from inmp.world.sim import EGO_SIZE, MAX_STEER, World

ON_LANE = 2.6  # [m] |lateral offset| under which a vehicle occupies a lane


def idm(
    v: float,
    v0: float,
    gap: float | None,
    dv: float,
    a_max: float = 2.5,
    b: float = 3.5,
    s0: float = 2.5,
    headway: float = 1.0,
    delta: float = 4.0,
) -> float:
    """Intelligent Driver Model acceleration; gap is bumper to bumper, dv = v - v_leader."""
    acc = a_max * (1.0 - (max(v, 0.0) / max(v0, 0.1)) ** delta)
    if gap is not None:
        s_star = s0 + max(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b)))
        acc -= a_max * (s_star / max(gap, 0.1)) ** 2
    return float(acc)


def pure_pursuit(ego: np.ndarray, path: Polyline, lookahead: float) -> float:
    """Front-wheel angle steering ego [5] towards the point ``lookahead`` m ahead on path.

    highway-env's bicycle turns at v sin(beta) / (L/2) with beta = atan(tan(delta) / 2); pure
    pursuit asks for curvature 2 sin(alpha) / lookahead, so delta is solved from both.
    """
    s, _ = path.project(ego[None, :2])
    tx, ty = path.point_at(s[0] + lookahead)
    alpha = np.arctan2(ty - ego[1], tx - ego[0]) - ego[2]
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    curvature = 2.0 * np.sin(alpha) / lookahead
    beta = np.arcsin(np.clip(curvature * EGO_SIZE[0] / 2.0, -1.0, 1.0))
    return float(np.clip(np.arctan(2.0 * np.tan(beta)), -MAX_STEER, MAX_STEER))


class _LaneView:
    """The traffic on one lane, in its Frenet frame, sorted by s."""

    def __init__(self, path: Polyline, traffic: dict):
        s, d = (
            path.project(traffic["states"][:, :2])
            if len(traffic["ids"])
            else (np.zeros(0), np.zeros(0))
        )
        on = np.abs(d) < ON_LANE
        order = np.argsort(s[on], kind="stable")
        pick = np.flatnonzero(on)[order]
        heading = path.heading_at(np.clip(s[pick], 0.0, path.length))
        st = traffic["states"][pick]
        self.s = s[pick]
        self.v = st[:, 3] * np.cos(heading) + st[:, 4] * np.sin(heading)
        self.length = traffic["length"][pick]
        self.coop = traffic["cooperative"][pick]
        self.ids = traffic["ids"][pick]

    def leader(self, s_ego: float) -> int | None:
        ahead = np.flatnonzero(self.s > s_ego)
        return int(ahead[0]) if len(ahead) else None

    def follower(self, s_ego: float) -> int | None:
        behind = np.flatnonzero(self.s <= s_ego)
        return int(behind[-1]) if len(behind) else None


class ExpertDriver:
    """Privileged merging / lane-changing driver (see the module docstring)."""

    def __init__(
        self,
        world: World,
        desired_speed: float | None = None,
        min_gap: float = 2.0,
        front_headway: float = 0.5,
        rear_headway: float = 0.8,
        coop_rear_headway: float = 0.3,
        ttc_min: float = 3.0,
        lookahead_time: float = 1.1,
        end_margin: float = 12.0,
        slot_reach: float = 60.0,
        interactive: bool = True,
        follow_s0: float = 2.5,
        follow_headway: float = 1.0,
        lateral_offset: float = 0.0,
    ):
        self.w = world
        self.interactive = bool(interactive)
        self.v0 = desired_speed or float(np.mean(world.cfg.speed_range)) + 2.0
        self.min_gap, self.ttc_min = min_gap, ttc_min
        self.front_headway, self.rear_headway = front_headway, rear_headway
        self.coop_rear_headway = coop_rear_headway
        self.lookahead_time, self.end_margin = lookahead_time, end_margin
        self.slot_reach = slot_reach
        # IDM's jam distance and time headway behind the leader; lateral_offset [m]: the path
        # followed is the lane's centreline shifted that far to the left (data drivers only)
        self.follow_s0, self.follow_headway = follow_s0, follow_headway
        self.lateral_offset = lateral_offset
        self.plan = [world.layout.paths[name] for name in world.layout.plan]
        self.k = 0  # index in plan of the lane we are on
        self.changing = False  # moving to plan[k + 1]
        self.slot: int | None = None  # id of the car we plan to merge behind (-2: none ahead)

    # -- gaps --------------------------------------------------------------------------
    def _gap_ok(self, lane: _LaneView, s_e: float, v_e: float, relax: float = 1.0) -> bool:
        """Front and rear gaps on ``lane`` acceptable for a lane change now."""
        half = EGO_SIZE[0] / 2
        f, r = lane.leader(s_e), lane.follower(s_e)
        if f is not None:
            gap = lane.s[f] - s_e - half - lane.length[f] / 2
            close = v_e - lane.v[f]
            if gap < relax * (self.min_gap + self.front_headway * v_e) or (
                close > 0 and gap / close < relax * self.ttc_min
            ):
                return False
        if r is not None:
            gap = s_e - lane.s[r] - half - lane.length[r] / 2
            close = lane.v[r] - v_e
            hw = self.coop_rear_headway if lane.coop[r] else self.rear_headway
            if gap < relax * (self.min_gap + hw * lane.v[r]) or (
                close > 0 and gap / close < relax * self.ttc_min
            ):
                return False
        return True

    def _slot_acc(self, lane: _LaneView, s_e: float, v_e: float, ahead_limit: float) -> float:
        """Acceleration lining the ego up with the nearest acceptable slot on ``lane``.

        ahead_limit: furthest s reachable without passing our own lane's leader. Slots further
        than ``slot_reach`` are ignored (in a dense stream the tail slot is far behind: waiting
        for it would stop the ego); without a slot the ego matches the stream's speed.
        """
        half = EGO_SIZE[0] / 2
        best = None
        for r in [None] + list(range(len(lane.s))):
            f = 0 if r is None else (r + 1 if r + 1 < len(lane.s) else None)
            if r is None and len(lane.s) == 0:
                f = None
            lo, hi, v_slot = -np.inf, np.inf, self.v0
            if r is not None:
                hw = self.coop_rear_headway if lane.coop[r] else self.rear_headway
                lo = lane.s[r] + lane.length[r] / 2 + half + self.min_gap + hw * lane.v[r]
                v_slot = lane.v[r]
            if f is not None:
                hi = (
                    lane.s[f]
                    - lane.length[f] / 2
                    - half
                    - self.min_gap
                    - self.front_headway * lane.v[f]
                )
                v_slot = lane.v[f] if r is None else 0.5 * (lane.v[r] + lane.v[f])
            coop = r is not None and lane.coop[r]
            if (hi < lo and not coop) or lo > ahead_limit:
                continue
            hi = min(hi, ahead_limit)
            # Aim at the slot's middle: its edges are exactly the acceptance thresholds.
            target = (
                float(np.clip(s_e, lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo)))
                if np.isfinite(hi - lo) and lo <= hi
                else float(np.clip(s_e, lo, hi))
                if lo <= hi
                else lo
            )
            if abs(target - s_e) > self.slot_reach:
                continue
            rid = -2 if r is None else int(lane.ids[r])
            cost = (
                abs(target - s_e)
                + 2.0 * abs(v_slot - v_e)
                - (5.0 if coop else 0.0)
                - (10.0 if rid == self.slot else 0.0)
            )
            if best is None or cost < best[0]:
                best = (cost, target, v_slot, rid)
        if best is None:
            if len(lane.s) == 0:
                return idm(v_e, self.v0 * 0.6, None, 0.0)
            v_near = lane.v[np.argmin(np.abs(lane.s - s_e))]
            return float(np.clip(0.8 * (v_near - v_e), -3.5, 2.0))
        _, target, v_slot, self.slot = best
        return float(np.clip(0.35 * (target - s_e) + 0.8 * (v_slot - v_e), -3.5, 2.0))

    # -- control ---------------------------------------------------------------------------
    def act(self) -> tuple[float, float]:
        """(acceleration [m/s^2], steering [rad]) for the current world state."""
        ego = self.w.ego_state()
        v_e = float(np.hypot(ego[3], ego[4]))
        traffic = self.w.traffic()
        if not self.interactive:
            traffic = dict(traffic, cooperative=np.zeros_like(traffic["cooperative"]))
        here = self.plan[self.k]
        nxt = self.plan[self.k + 1] if self.k + 1 < len(self.plan) else None
        if nxt is not None and self.changing:
            _, d = nxt.project(ego[None, :2])
            if abs(d[0]) < 0.5:
                self.k, self.changing, self.slot = self.k + 1, False, None
                here, nxt = nxt, (self.plan[self.k + 1] if self.k + 1 < len(self.plan) else None)
        track = nxt if self.changing else here
        lanes = [track] + ([here] if self.changing else [])
        acc = min(self._follow(_LaneView(p, traffic), p, ego, v_e) for p in lanes)
        if nxt is not None:
            acc = min(acc, self._change(traffic, nxt, here, ego, v_e))
        lookahead = float(np.clip(self.lookahead_time * v_e + 4.0, 6.0, 35.0))
        if self.lateral_offset:  # steer the point lateral_offset to the right onto the path
            ego = ego.copy()
            ego[0] += self.lateral_offset * np.sin(ego[2])
            ego[1] -= self.lateral_offset * np.cos(ego[2])
        return acc, pure_pursuit(ego, nxt if self.changing else here, lookahead)

    def _follow(self, lane: _LaneView, path: Polyline, ego: np.ndarray, v_e: float) -> float:
        s_e = float(path.project(ego[None, :2])[0][0])
        f = lane.leader(s_e)
        if f is None:
            return idm(v_e, self.v0, None, 0.0)
        gap = lane.s[f] - s_e - EGO_SIZE[0] / 2 - lane.length[f] / 2
        return idm(
            v_e, self.v0, gap, v_e - lane.v[f], s0=self.follow_s0, headway=self.follow_headway
        )

    def _change(
        self, traffic: dict, nxt: Polyline, here: Polyline, ego: np.ndarray, v_e: float
    ) -> float:
        """Decide / abort the change to ``nxt``; returns the acceleration bound it imposes."""
        lane = _LaneView(nxt, traffic)
        x0, x1 = self.w.layout.change_window
        lane_ends = here.points[-1, 0] < self.w.layout.end_x - 1.0
        deadline = x1 - self.end_margin if lane_ends else x1
        s_n = float(nxt.project(ego[None, :2])[0][0])
        if self.changing:
            d_here = abs(float(here.project(ego[None, :2])[1][0]))
            if d_here < 2.0 and ego[0] < deadline and not self._gap_ok(lane, s_n, v_e, 0.5):
                self.changing = False
            else:
                return np.inf
        # Urgency: thresholds relax linearly to 60 % over the last 40 m before the deadline.
        relax = float(np.clip(0.6 + 0.4 * (deadline - ego[0]) / 40.0, 0.6, 1.0))
        if x0 + 2.0 <= ego[0] < deadline + self.end_margin * 0.5 and self._gap_ok(
            lane, s_n, v_e, relax
        ):
            self.changing = True
            return np.inf
        own = _LaneView(here, traffic)
        s_h = float(here.project(ego[None, :2])[0][0])
        f = own.leader(s_h)
        # Our own IDM keeps ~(2.5 m + 1 s) behind our leader: slots beyond are unreachable.
        limit = (
            np.inf
            if f is None
            else s_n + own.s[f] - s_h - own.length[f] / 2 - EGO_SIZE[0] / 2 - 2.5 - v_e
        )
        acc = self._slot_acc(lane, s_n, v_e, limit) if ego[0] < deadline else np.inf
        if lane_ends:
            stop = here.length - self.end_margin - EGO_SIZE[0] / 2 - s_h
            # Brake for the lane's end as late as comfortable, to keep speed for merging.
            need = v_e**2 / (2.0 * max(stop, 0.1))
            if need > 4.0 or stop < 1.0:
                acc = min(acc, -need)
        return acc

    def __call__(self, world: World) -> tuple[float, float]:
        return self.act()


class NonInteractiveExpert(ExpertDriver):
    """``ExpertDriver(interactive=False)`` as a policy class for ``run_episode``."""

    def __init__(self, world: World, **params):
        super().__init__(world, interactive=False, **params)


class CarelessMerger(ExpertDriver):
    """The careless merger: the expert minus gap acceptance; changes lane as soon as allowed."""

    def __init__(self, world: World):
        super().__init__(
            world,
            min_gap=-1e3,
            front_headway=0.0,
            rear_headway=0.0,
            coop_rear_headway=0.0,
            ttc_min=0.0,
        )


class CloseDriver(ExpertDriver):
    """A data driver for close-range perception: it tailgates (IDM jam distance 0.5 m, 0.15 s
    headway, 4 m/s above the expert's desired speed), accepts tight gaps (0.5 m + 0.1 s, TTC
    1 s) and follows its lane 0.6-1.4 m left of the centreline (drawn from the world's seed),
    so cars pass right beside it and right ahead. The expert keeps its distance: in the train
    split no car comes within 3.5 m beside it or 9 m ahead in its lane. Seeds 40000-40029 of
    the default data mix, a t0 every 0.5 s with 4 s of future: a car within 3 m beside (|dx| <
    5 m) in 28 of 403, in its lane < 9 m ahead in 174 (expert: 0 and 0 of 483); all 30 reach
    the goal."""

    def __init__(self, world: World):
        offset = float(np.random.default_rng([int(world.seed), 41]).uniform(0.6, 1.4))
        super().__init__(
            world,
            min_gap=0.5,
            front_headway=0.1,
            rear_headway=0.1,
            coop_rear_headway=0.0,
            ttc_min=1.0,
            follow_s0=0.5,
            follow_headway=0.15,
            lateral_offset=offset,
        )
        self.v0 += 4.0


class LaneKeepingPolicy:
    """Naive driver: follows the lane it starts on at its start speed (IDM), never changes."""

    def __init__(self, world: World):
        self.w = world
        self.path = world.layout.paths[world.layout.plan[0]]
        self.v0 = max(float(np.hypot(*world.ego_state()[3:5])), 1.0)

    def act(self) -> tuple[float, float]:
        ego = self.w.ego_state()
        v_e = float(np.hypot(ego[3], ego[4]))
        lane = _LaneView(self.path, self.w.traffic())
        s_e = float(self.path.project(ego[None, :2])[0][0])
        f = lane.leader(s_e)
        gap = None if f is None else lane.s[f] - s_e - EGO_SIZE[0] / 2 - lane.length[f] / 2
        acc = idm(v_e, self.v0, gap, 0.0 if f is None else v_e - lane.v[f])
        return acc, pure_pursuit(ego, self.path, float(np.clip(v_e + 4.0, 6.0, 35.0)))

    def __call__(self, world: World) -> tuple[float, float]:
        return self.act()


# Drivers an episode of the store can be generated with (``data.synthetic.extra_train.driver``).
DRIVERS: dict[str, type] = {
    "expert": ExpertDriver,
    "careless": CarelessMerger,
    "close": CloseDriver,
}
