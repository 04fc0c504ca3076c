"""Run a scenario in SUMO with some of its vehicles driven by a fitted model, and measure what happened.

Each SUMO step (the model's step, 0.2 s by default) :func:`run_scenario` reads every vehicle's state,
the leader and gap of each model-driven vehicle (``vehicle.getLeader``; SUMO's gap excludes the follower's
``minGap``, added back so that the model sees the bumper-to-bumper gap it was fitted on), advances all
model-driven vehicles at once through :class:`~bayes_cf.sumo.controller.ModelDrivers` (where a vehicle's
lane ends before its route does, an acceleration lane, the lane's end is a standing leader, ``:lane-end``,
when it is nearer than the vehicle ahead: SUMO's safe speed, which would brake for it, does not drive these
vehicles; SUMO's lane changing takes them off the lane) and sets their
speeds for the next step (``vehicle.setSpeed``). SUMO integrates positions with its ballistic update,
``x += (v_old + v_new) dt / 2``, the project's own. The model-driven vehicles' speed mode (``speed_mode``,
default 24) leaves out SUMO's safe speed and its acceleration and deceleration bounds (bits 0-2: SUMO's
car-following model does not drive them) and keeps its right of way at junctions and its braking for red
lights (bits 3, 4); lane changing is SUMO's. A model-driven vehicle that would reach its leader stops at a
zero gap behind it, the project's rule (:mod:`bayes_cf.simulate.physics`), and the contact is counted;
SUMO's own collisions (``simulation.getCollisions``) are counted beside them as events (a pair of vehicles
coming into contact), and SUMO's safety statistics (emergency stops and emergency braking) are read from its
statistics output. The summary's ``collisions`` counts each contact and each SUMO collision once (a stopped
vehicle that overlapped all the same is one event).
"""

from __future__ import annotations

import math
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cf.errors import BayesCFError
from bayes_cf.simulate.platoon import TTC_CRITICAL
from bayes_cf.sumo.controller import FREE_GAP_DEFAULT, ModelDrivers
from bayes_cf.sumo.engine import binary, connection
from bayes_cf.sumo.scenarios import MODEL_TYPE, Scenario

__all__ = ["CONTACT_RULES", "DEFAULT_SPEED_MODE", "LOOKAHEAD", "SumoRun", "TRAJECTORY_COLUMNS", "ring_waves",
           "run_scenario"]

#: SUMO's speed mode for model-driven vehicles: right of way (bit 3) and red lights (bit 4) only.
DEFAULT_SPEED_MODE = 24
#: How far ahead (m) a vehicle looks for its leader (the controller's free-road gap).
LOOKAHEAD = FREE_GAP_DEFAULT
#: The leader a model-driven vehicle sees at the end of a lane that ends (a standing obstacle).
LANE_END = ":lane-end"
#: What happens when a model-driven vehicle would reach its leader (see :func:`run_scenario`).
CONTACT_RULES = ("stop", "sumo")
#: Below this speed oscillation (m/s, max - min) a ring has no wave whose speed could be measured.
WAVE_AMPLITUDE_MIN = 1.0
#: Nor with fewer seconds than this after the settling time.
WAVE_SETTLED_MIN = 60.0


@dataclass
class SumoRun:
    """What a run produced: one row per vehicle and step in ``trajectories``, and its measures."""

    scenario: Scenario
    trajectories: pd.DataFrame
    collisions: pd.DataFrame
    info: dict = field(default_factory=dict)
    #: the model's vehicles stopped at a zero gap behind their leader (the contact rule)
    contacts: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["t", "vehicle", "leader",
                                                                                   "closing_speed"]))

    def summary(self) -> dict:
        tr = self.trajectories
        led = tr[np.isfinite(tr["gap"]) & (tr["leader"] != LANE_END)]
        with np.errstate(divide="ignore", invalid="ignore"):
            closing = led["v"] - led["leader_v"]
            ttc = np.where(closing > 0, led["gap"] / closing, np.inf)
        out = {"scenario": self.scenario.name, "steps": int(tr["step"].max() + 1) if len(tr) else 0,
               "vehicles": int(tr["vehicle"].nunique()),
               "model_vehicles": int(tr.loc[tr["model"], "vehicle"].nunique()),
               "collisions": int(len(self.contacts) + (~self.collisions["after_contact"].astype(bool)).sum()),
               "contacts": int(len(self.contacts)), "sumo_collision_events": int(len(self.collisions)),
               "vehicles_collided": len(set(self.collisions["collider"]) | set(self.collisions["victim"])
                                        | set(self.contacts["vehicle"])),
               "min_gap": float(led["gap"].min()) if len(led) else None,
               "share_ttc_under_1_5s": float(np.mean(ttc < TTC_CRITICAL)) if len(led) else None,
               "mean_speed": float(tr["v"].mean()) if len(tr) else None, **self.info.get("sumo_safety", {}),
               "controller": self.info.get("controller", {})}
        if self.scenario.name == "ring":
            out.update(ring_waves(self))
        if self.scenario.name == "platoon":
            out.update(platoon_amplification(self))
        if self.scenario.name == "merge":
            out.update(merge_flow(self))
        return out


def _start(conn, scenario: Scenario, out: Path, gui: bool, fcd: bool):
    opts = [binary("sumo", gui=gui), *scenario.options(), "--statistic-output", str(out / "statistics.xml")]
    if fcd:
        opts += ["--fcd-output", str(out / "fcd.xml")]
    if gui:
        opts += ["--start", "true", "--quit-on-end", "true"]
    if conn.__name__ == "traci":  # traci prints its connection retries: not the user's business
        import contextlib
        import io
        import subprocess

        with contextlib.redirect_stdout(io.StringIO()):
            conn.start(opts, stdout=subprocess.DEVNULL)
    else:
        conn.start(opts)


#: One simulation at a time per process: libsumo holds one, and traci's default connection is one.
_ONE_AT_A_TIME = threading.Lock()


def run_scenario(model, scenario: Scenario, out, draws: dict | None = None, seed: int = 0,
                 engine: str = "libsumo", gui: bool = False, residual: str = "conditioned",
                 conditioning: str = "exact", limits=None, speed_mode: int = DEFAULT_SPEED_MODE,
                 fcd: bool = True, lookahead: float = LOOKAHEAD, progress=None, z=None,
                 contact: str = "stop", history: int | None = None) -> SumoRun:
    """Drive ``scenario`` for its duration; the vehicles of type ``model`` by ``model`` (``None``: SUMO drives
    every vehicle, a baseline).

    ``contact``: ``"stop"`` (the default, the project's rule of :mod:`bayes_cf.simulate.physics`): a model-driven
    vehicle whose speed would take it past its leader's rear within the step (the leader's next speed being
    its own next speed where the model drives it too, its current speed where SUMO does) gets the speed
    that ends the step at a zero gap, at least 0, and the contact is an event (``contacts``), counted with
    SUMO's collisions (a vehicle that would pass its leader's rear even at a next speed of 0 overlaps it,
    and SUMO records that collision too); ``"sumo"``: no rule, SUMO's collision detection alone (colliding
    vehicles are kept, ``--collision.action warn``, and may overlap).

    ``z``: optional ``(steps, vehicles)`` standard normals for the residual, indexed by the scenario's
    vehicle order (``scenario.order``, leader excluded), so that a platoon in SUMO can use the draws of
    :func:`~bayes_cf.simulate.simulate_platoon`. ``history``: the residual window in steps (default
    :class:`~bayes_cf.sumo.ModelDrivers`'). ``progress``: called with the step after each step.
    """
    if contact not in CONTACT_RULES:
        raise ValueError(f"contact must be one of {', '.join(CONTACT_RULES)}, got {contact!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    drivers = None if model is None else ModelDrivers(model, draws=draws, seed=seed, conditioning=conditioning,
                                                      residual=residual, limits=limits, history=history,
                                                      free_gap=lookahead)
    loop = _Loop(connection(engine), scenario, drivers, speed_mode, lookahead, contact, z)
    with _ONE_AT_A_TIME:
        _start(loop.conn, scenario, out, gui, fcd)
        try:
            loop.run(progress)
        finally:
            loop.conn.close()
    info = {"sumo_safety": _safety(out / "statistics.xml"), "engine": engine, "speed_mode": int(speed_mode),
            "seed": int(seed), "residual": residual, "conditioning": conditioning, "contact": contact,
            "seconds": {k: round(v, 3) for k, v in loop.seconds.items()}}
    if drivers is not None:
        info["controller"] = {**drivers.counts, "history": drivers.H, "free_gap": drivers.free_gap,
                              "limits": drivers.limits.to_dict(),
                              "posterior_draws": len(next(iter(drivers.draws.values()))) if drivers.draws else 0}
    return SumoRun(scenario, pd.DataFrame(loop.rows, columns=TRAJECTORY_COLUMNS),
                   pd.DataFrame(loop.collisions, columns=COLLISION_COLUMNS),
                   info, contacts=pd.DataFrame(loop.contacts, columns=["t", "vehicle", "leader", "closing_speed"]))


#: SUMO's collision events (``after_contact``: the collider had just been stopped by the contact rule and
#: overlapped all the same, one event with its contact).
COLLISION_COLUMNS = ["t", "collider", "victim", "closing_speed", "type", "lane", "after_contact"]
#: The columns of a run's trajectory table, one row per vehicle and step; ``a`` is SUMO's acceleration over
#: the step that led to the row's state.
TRAJECTORY_COLUMNS = ["step", "t", "vehicle", "vtype", "model", "edge", "lane", "distance", "x", "y", "v", "a",
                      "leader", "gap", "leader_v"]


class _Loop:
    """The simulation loop of :func:`run_scenario`: read every vehicle, drive the model's, step SUMO."""

    def __init__(self, conn, scenario: Scenario, drivers, speed_mode: int, lookahead: float, contact: str, z):
        self.conn, self.scenario, self.drivers = conn, scenario, drivers
        self.speed_mode, self.lookahead, self.contact = int(speed_mode), lookahead, contact
        self.z = None if z is None else np.asarray(z)
        self.column = {vid: j for j, vid in enumerate(v for v in scenario.order if v != scenario.leader)}
        self.rows, self.collisions, self.contacts = [], [], []
        self.types, self.min_gaps, self.lanes = {}, {}, {}
        self.touching, self.in_contact = set(), set()
        #: wall seconds spent in SUMO's steps, in reading the vehicles and in the model's batch steps
        self.seconds = {"sumo_step": 0.0, "read": 0.0, "model": 0.0}

    def run(self, progress) -> None:
        dt = self.scenario.dt
        K = int(round(self.scenario.duration / dt))
        clock, sec = time.perf_counter, self.seconds
        self.conn.simulationStep()   # inserts the vehicles departing at 0: their state is the run's step 0
        present = len(self.conn.vehicle.getIDList())
        if present < self.scenario.at_start:
            raise BayesCFError(f"{self.scenario.folder}: SUMO inserted {present} of the scenario's "
                               f"{self.scenario.at_start} vehicles at the start (too dense for its vehicle types)")
        for k in range(K + 1):
            t0 = clock()
            state, lead_v = self._read(k, k * dt)
            t1 = clock()
            sec["read"] += t1 - t0
            if k == K:
                break
            self._drive(k, k * dt, dt, state, lead_v)
            t2 = clock()
            sec["model"] += t2 - t1
            self.conn.simulationStep()
            sec["sumo_step"] += clock() - t2
            self._collisions((k + 1) * dt)
            if self.drivers is not None:
                self.drivers.remove(self.conn.simulation.getArrivedIDList())
            if progress is not None:
                progress(k + 1)

    def _read(self, k: int, t: float):
        """Every vehicle's state now (a row each), with its leader and the bumper-to-bumper gap to it."""
        veh = self.conn.vehicle
        driven = self.drivers is not None
        state = {}
        for vid in veh.getIDList():
            if vid not in self.types:
                self._new_vehicle(vid)
            got = veh.getLeader(vid, self.lookahead)
            lid, gap = (got[0], float(got[1]) + self.min_gaps[vid]) if got and got[0] else (None, math.nan)
            road = veh.getRoadID(vid)
            if driven and self.types[vid] == MODEL_TYPE:
                end = self._lane_end(vid, road)
                if end is not None and end < self.lookahead and not (gap <= end):
                    lid, gap = LANE_END, end
            state[vid] = (veh.getSpeed(vid), veh.getAcceleration(vid), lid, gap, veh.getDistance(vid), road,
                          veh.getLaneIndex(vid), *veh.getPosition(vid))
        lead_v = {}
        for vid, (v, a, lid, gap, dist, road, lane, px, py) in state.items():
            if lid == LANE_END:
                lv = lead_v[vid] = 0.0
            else:
                lv = lead_v[vid] = state[lid][0] if lid in state else (veh.getSpeed(lid) if lid else math.nan)
            self.rows.append((k, t, vid, self.types[vid], driven and self.types[vid] == MODEL_TYPE, road, lane, dist,
                              px, py, v, a, lid or "", gap, lv))
        return state, lead_v

    def _lane_end(self, vid: str, road: str):
        """The distance (m) to the end of the vehicle's lane where that lane ends before its route does (an
        acceleration lane: SUMO's ``getBestLanes`` says the lane allows no continuation), else ``None``."""
        veh = self.conn.vehicle
        if road.startswith(":"):
            return None
        lanes = self.lanes.get(road)
        if lanes is None:
            lanes = self.lanes[road] = self.conn.edge.getLaneNumber(road)
        if lanes < 2:
            return None
        lane = veh.getLaneID(vid)
        for best in veh.getBestLanes(vid):
            if best[0] == lane:
                return None if best[4] else max(float(best[1]) - veh.getLanePosition(vid), 0.0)
        return None

    def _new_vehicle(self, vid: str) -> None:
        veh = self.conn.vehicle
        self.types[vid] = veh.getTypeID(vid)
        self.min_gaps[vid] = veh.getMinGap(vid)
        if self.types[vid] == MODEL_TYPE and self.drivers is not None:
            veh.setSpeedMode(vid, self.speed_mode)
        if vid == self.scenario.leader:
            veh.setSpeedMode(vid, 0)

    def _drive(self, k: int, t: float, dt: float, state: dict, lead_v: dict) -> None:
        """The model's vehicles' speeds for the next step (and the platoon leader's)."""
        veh = self.conn.vehicle
        ctrl = [vid for vid in state if self.types[vid] == MODEL_TYPE] if self.drivers is not None else []
        if ctrl:
            gaps = np.array([state[v][3] for v in ctrl])
            speeds = np.array([state[v][0] for v in ctrl])
            closing = np.array([state[v][0] - lead_v[v] if math.isfinite(state[v][3]) else 0.0 for v in ctrl])
            zk = None if self.z is None else self.z[k, [self.column[v] for v in ctrl]]
            res = self.drivers.step(ctrl, gaps, closing, speeds, t, z=zk)
            wanted = dict(zip(ctrl, res["v"].tolist()))
            v_next = dict(wanted)
            if self.contact == "stop":
                stopped = _stop_behind(v_next, state, lead_v, dt)
                for vid in sorted(stopped - self.in_contact):
                    self.contacts.append((round((k + 1) * dt, 6), vid, state[vid][2], wanted[vid] - lead_v[vid]))
                self.in_contact = stopped
            for vid in ctrl:
                veh.setSpeed(vid, float(v_next[vid]))
        leader = self.scenario.leader
        if leader and leader in state:
            veh.setSpeed(leader, float(self.scenario.leader_speed(np.array([t + dt]))[0]))

    def _collisions(self, t: float) -> None:
        """SUMO's collisions of the step just made; a pair still in contact from the step before is not new."""
        now = set()
        for c in self.conn.simulation.getCollisions():
            key = (c.collider, c.victim)
            now.add(key)
            if key not in self.touching:   # after_contact: the collider was just stopped by the contact rule
                self.collisions.append((round(t, 6), c.collider, c.victim, c.colliderSpeed - c.victimSpeed, c.type,
                                        c.lane, c.collider in self.in_contact))
        self.touching = now


def _stop_behind(v_next: dict, state: dict, lead_v: dict, dt: float) -> set:
    """The project's contact rule through the next speed alone, in place: a model-driven vehicle whose next
    speed would take it past its leader's rear within the step (the leader moving at its own next speed
    where the model drives it too, at its current speed where SUMO does) gets the next speed
    ``max(0, min(cap, v_leader_next))``, ``cap`` the speed that ends the step at a zero gap: it stops behind
    its leader, no faster than it, as :func:`~bayes_cf.simulate.physics.stop_behind` has it. Returns the
    vehicles so stopped. A vehicle stopped this way may stop its own follower: a work list re-checks the
    followers of every vehicle whose speed was lowered (speeds only fall, so it ends)."""
    followers: dict = {}
    for vid in v_next:
        lid = state[vid][2]
        if lid in v_next:
            followers.setdefault(lid, []).append(vid)
    stopped = set()
    todo = list(v_next)
    while todo:
        vid = todo.pop()
        _, _, lid, gap = state[vid][:4]
        if not lid or not math.isfinite(gap):
            continue
        lv = lead_v[vid]
        lv_next = v_next.get(lid, lv)
        cap = 2.0 * (gap + 0.5 * (lv + lv_next) * dt) / dt - state[vid][0]
        if v_next[vid] > cap + 1e-9:
            new = max(0.0, min(cap, lv_next))
            if new < v_next[vid]:
                v_next[vid] = new
                todo.extend(followers.get(vid, ()))
            stopped.add(vid)
    return stopped


def _safety(path: Path) -> dict:
    """SUMO's own safety counts from its statistics output (``<safety>``)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return {}
    node = root.find("safety")
    if node is None:
        return {}
    out = {}
    for key, name in (("emergencyStops", "sumo_emergency_stops"), ("emergencyBraking", "sumo_emergency_braking"),
                      ("collisions", "sumo_collisions")):
        if key in node.attrib:
            out[name] = int(float(node.attrib[key]))
    return out


# ---------------------------------------------------------------------- measures
def ring_positions(run: SumoRun) -> pd.DataFrame:
    """``vehicle, t, ring_pos, v``: each vehicle's position along the ring (m from the ring's start)."""
    tr = run.trajectories
    start = run.scenario.info["start_ring_position"]
    L = run.scenario.info["length"]
    pos = (tr["vehicle"].map(start) + tr["distance"]) % L
    return pd.DataFrame({"vehicle": tr["vehicle"], "t": tr["t"], "ring_pos": pos, "v": tr["v"]})


def ring_waves(run: SumoRun, settle: float | None = None) -> dict:
    """The ring's stop-and-go wave over the second half of the run (or after ``settle`` s).

    ``oscillation_amplitude``: the mean over vehicles of each one's speed range (max - min, m/s and km/h).
    ``wave_speed_kmh``: the jam's speed along the road (negative: upstream), ``v_mean - d / tau`` with ``d``
    the mean distance between consecutive vehicles (ring length / vehicles), ``v_mean`` the mean speed and
    ``tau`` the median over consecutive pairs of the lag (0.2 to 20 s) that maximises the correlation of the
    follower's speed with its leader's: the time the disturbance takes to pass one vehicle back. ``None``
    where the speeds oscillate by less than :data:`WAVE_AMPLITUDE_MIN` or fewer than
    :data:`WAVE_SETTLED_MIN` seconds are measured.
    """
    tr = run.trajectories
    settle = tr["t"].max() / 2 if settle is None else settle
    late = tr[tr["t"] >= settle]
    V = late.pivot(index="t", columns="vehicle", values="v")
    amp = (V.max() - V.min())
    res = {"oscillation_amplitude": float(amp.mean()), "oscillation_amplitude_kmh": float(amp.mean() * 3.6),
           "speed_std": float(V.stack().std()), "wave_speed_kmh": None, "wave_lag_s": None}
    if amp.mean() < WAVE_AMPLITUDE_MIN or V.index[-1] - V.index[0] < WAVE_SETTLED_MIN:
        return res
    first = tr[tr["step"] == 0].set_index("vehicle")
    leader_of = first["leader"].to_dict()
    dt = run.scenario.dt
    max_lag = int(round(20.0 / dt))
    lags = []
    for vid, lid in leader_of.items():
        if lid not in V.columns or vid not in V.columns:
            continue
        f = V[vid].to_numpy() - V[vid].mean()
        g = V[lid].to_numpy() - V[lid].mean()
        best, best_c = None, -np.inf
        for j in range(1, min(max_lag, len(f) - 10)):
            c = np.dot(f[j:], g[:-j]) / (np.linalg.norm(f[j:]) * np.linalg.norm(g[:-j]) + 1e-12)
            if c > best_c:
                best, best_c = j, c
        if best is not None:
            lags.append(best * dt)
    if not lags:
        return res
    tau = float(np.median(lags))
    d = run.scenario.info["length"] / run.scenario.info["vehicles"]
    c = float(V.stack().mean()) - d / tau
    res.update(wave_speed_kmh=c * 3.6, wave_lag_s=tau)
    return res


def platoon_amplification(run: SumoRun) -> dict:
    """Speed amplitude (max - min after the leader's manoeuvre starts) of the last follower against the
    leader's, as :meth:`~bayes_cf.simulate.Platoon.string_stability` measures it."""
    tr = run.trajectories
    t0 = run.scenario.info.get("manoeuvre_start", 0.0)
    late = tr[tr["t"] >= t0]
    amp = late.groupby("vehicle")["v"].agg(lambda s: s.max() - s.min())
    order = [v for v in run.scenario.order if v in amp.index]
    if len(order) < 2 or amp[order[0]] <= 0:
        return {"last_vehicle_amplification": None}
    return {"last_vehicle_amplification": float(amp[order[-1]] / amp[order[0]])}


def merge_flow(run: SumoRun) -> dict:
    """Throughput (vehicles per hour crossing the measuring point downstream of the merge, after the first
    tenth of the run) and the mean speed there."""
    tr = run.trajectories
    at = run.scenario.info["measure_at"]
    on = tr[tr["edge"] == at["edge"]].copy()
    lane_pos = on.groupby("vehicle")["distance"].transform("min")
    on["beyond"] = on["distance"] - lane_pos
    T = tr["t"].max()
    t_from = 0.1 * T
    crossed = on[(on["beyond"] >= at["pos"]) & (on["t"] >= t_from)].groupby("vehicle")["t"].min()
    hours = (T - t_from) / 3600.0
    return {"throughput_veh_per_h": float(len(crossed) / hours) if hours > 0 else None,
            "model_share_measured": float(tr.drop_duplicates("vehicle")["model"].mean()) if len(tr) else None}
