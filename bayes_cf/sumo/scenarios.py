"""SUMO scenarios built at run time: the network by ``netconvert`` from plain XML nodes and edges, the
vehicles in a generated route file. Nothing binary is shipped; every file a run uses is written into its
output folder, so a run can be replayed with SUMO alone (``sumo -c scenario.sumocfg``).

Three scenarios (:data:`SCENARIOS`):

- ``ring``: a single-lane ring road, by default 22 vehicles on 230 m, the experiment on stop-and-go waves
  without a bottleneck (Sugiyama et al., 2008, New J. Phys. 10, 033001). The vehicles start at rest,
  evenly spaced with a seeded jitter of ``jitter`` m, the lane's speed limit 40 km/h (the drivers of the
  experiment were asked to cruise at 30 km/h and escaped the jam at up to 40 km/h). The limit is the desired
  speed of SUMO's own models; it does not bind the model's vehicles, whose desired speed is the model's.
- ``platoon``: a straight single-lane road with a leader that follows a
  :class:`~bayes_cf.simulate.TrapezoidLeader` speed profile and ``vehicles`` followers behind it at the
  model's equilibrium gap, the project's own platoon (:func:`~bayes_cf.simulate.simulate_platoon`) in SUMO.
- ``merge``: a two-lane road with an on-ramp and a 200 m acceleration lane, lane changing on; a share of
  the vehicles of both flows is driven by the model, the rest by SUMO's IDM.

In every scenario the model-driven vehicles have the vehicle type ``model``; a vehicle of any other type
is SUMO's. A collision is physical contact (``--collision.mingap-factor 0``), detected by SUMO, with the
vehicles kept in the simulation (``--collision.action warn``) so that nothing is hidden by a teleport
(``--time-to-teleport -1``).
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bayes_cf.errors import BayesCFError
from bayes_cf.sumo.engine import binary

__all__ = ["MODEL_TYPE", "SCENARIOS", "SUMO_MODELS", "Scenario", "highway", "merge", "platoon", "ring"]

SCENARIOS = ("ring", "platoon", "merge")
#: The vehicle type of the vehicles a bayes_cf model drives.
MODEL_TYPE = "model"
#: SUMO's own car-following models a scenario can be driven by instead (``carFollowModel`` values).
SUMO_MODELS = ("IDM", "EIDM", "Krauss")
VEHICLE_LENGTH = 5.0
#: SUMO's attributes of the model's vehicle type: no ``minGap`` (the model's gap is the bumper-to-bumper one,
#: and SUMO's insertion and lane changing then ask for no standstill gap the model did not learn), SUMO's
#: bounds wide (the project's physical limits apply).
MODEL_ATTRIBUTES = 'minGap="0" accel="5" decel="9" emergencyDecel="9"'
#: The standstill gap of SUMO's own models (their default ``minGap``), which an evenly filled ring must leave.
SUMO_MIN_GAP = 2.5


@dataclass
class Scenario:
    """A built scenario: its SUMO files and what the runner needs to know about it."""

    name: str
    folder: Path
    net: Path
    routes: Path
    dt: float
    duration: float
    info: dict = field(default_factory=dict)
    #: For ``platoon``: the leader's vehicle id and speed profile ``speed(t)``.
    leader: str | None = None
    leader_speed: object = None
    #: Vehicle ids in platoon order (front first) where the order is fixed.
    order: list = field(default_factory=list)
    #: Vehicles that depart at time 0 (checked after SUMO's first step: all of them must be on the road).
    at_start: int = 0

    def options(self) -> list[str]:
        """SUMO's command-line options for this scenario (without the program)."""
        return ["-n", str(self.net), "-r", str(self.routes), "--step-length", f"{self.dt:g}",
                "--step-method.ballistic", "true", "--collision.action", "warn", "--collision.mingap-factor", "0",
                "--collision.check-junctions", "true", "--time-to-teleport", "-1", "--no-step-log", "true",
                "--duration-log.disable", "true", "--no-warnings", "true", "--seed", str(self.info.get("seed", 0)),
                "--end", f"{self.duration + self.dt:.10g}"]


def _netconvert(folder: Path, nodes: str, edges: str, extra: tuple = ()) -> Path:
    (folder / "net.nod.xml").write_text(f"<nodes>\n{nodes}\n</nodes>\n")
    (folder / "net.edg.xml").write_text(f"<edges>\n{edges}\n</edges>\n")
    net = folder / "net.net.xml"
    cmd = [binary("netconvert"), "-n", str(folder / "net.nod.xml"), "-e", str(folder / "net.edg.xml"),
           "-o", str(net), "--no-turnarounds", "true", "--offset.disable-normalization", "true", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0 or not net.exists():
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise BayesCFError(f"{folder}: netconvert could not build the scenario's network: {tail[0]}")
    return net


def _vtype(vid: str, cf: str, max_speed: float, extra: str = "") -> str:
    return (f'<vType id="{vid}" carFollowModel="{cf}" length="{VEHICLE_LENGTH:g}" maxSpeed="{max_speed:.6g}" '
            f'speedFactor="1" speedDev="0" {extra}/>')


def _placed(vtype: str) -> str:
    """The model's vehicles are placed where the scenario puts them, at the model's own gaps and speeds:
    SUMO's insertion checks, which judge a gap by SUMO's car-following model, do not apply to them."""
    return ' insertionChecks="none"' if vtype == MODEL_TYPE else ""


def idm_vtype_attributes(params: dict, dt: float) -> str:
    """SUMO's IDM attributes for the project's IDM parameters: ``accel = a``, ``decel = b``, ``tau = T``,
    ``minGap = s0``, ``delta``, and ``stepping = dt`` (one IDM update per SUMO step, as the project's)."""
    return (f'accel="{params["a"]:.10g}" decel="{params["b"]:.10g}" tau="{params["T"]:.10g}" '
            f'minGap="{params["s0"]:.10g}" delta="{params.get("delta", 4.0):.10g}" stepping="{dt:.10g}" '
            'emergencyDecel="9" ')


def check_ring(vehicles: int, length: float) -> None:
    """Refuse a ring that cannot hold its vehicles (one line): each needs its length and SUMO's standstill gap
    (so that SUMO's own models, the baselines, can be inserted on the same ring)."""
    if vehicles < 2:
        raise BayesCFError(f"--vehicles must be at least 2, got {vehicles}")
    need = VEHICLE_LENGTH + SUMO_MIN_GAP + 0.1
    if length < vehicles * need:
        raise BayesCFError(f"{vehicles} vehicles do not fit on a ring of {length:g} m (each needs {need:g} m: "
                           f"its {VEHICLE_LENGTH:g} m and a standstill gap of {SUMO_MIN_GAP:g} m); at most "
                           f"{int(length // need)}")


def ring(folder, vehicles: int = 22, length: float = 230.0, duration: float = 600.0, dt: float = 0.2,
         driver: str = MODEL_TYPE, seed: int = 0, jitter: float = 0.5, speed_limit: float = 40.0 / 3.6,
         idm: dict | None = None) -> Scenario:
    """The ring road: ``vehicles`` vehicles on a single lane of ``length`` m (two half-circle edges).

    ``driver`` is :data:`MODEL_TYPE` (every vehicle driven by the model) or one of :data:`SUMO_MODELS` (SUMO's
    own model with its default parameters; ``idm`` gives the IDM's parameters instead, for the cross-check).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    check_ring(int(vehicles), float(length))
    r = length / (2.0 * math.pi)
    n_pts = 48

    def arc(a0, a1):
        return " ".join(f"{r * math.cos(a0 + (a1 - a0) * i / n_pts):.4f},{r * math.sin(a0 + (a1 - a0) * i / n_pts):.4f}"
                        for i in range(n_pts + 1))

    half = length / 2.0
    nodes = (f'<node id="e" x="{r:.4f}" y="0" type="priority"/>\n'
             f'<node id="w" x="{-r:.4f}" y="0" type="priority"/>')
    edges = (f'<edge id="top" from="e" to="w" numLanes="1" speed="{speed_limit:.6g}" shape="{arc(0, math.pi)}" '
             f'length="{half:.6f}"/>\n'
             f'<edge id="bottom" from="w" to="e" numLanes="1" speed="{speed_limit:.6g}" '
             f'shape="{arc(math.pi, 2 * math.pi)}" length="{half:.6f}"/>')
    net = _netconvert(folder, nodes, edges, ("--no-internal-links", "true"))
    laps = int(math.ceil(duration * 40.0 / length)) + 2
    rng = np.random.default_rng([int(seed), 0x5A11])
    spacing = length / vehicles
    room = 0.5 * (spacing - VEHICLE_LENGTH - SUMO_MIN_GAP - 0.1)   # every gap stays above the standstill gap
    offsets = np.clip(rng.normal(0.0, jitter, vehicles), -room, room) if jitter > 0 else np.zeros(vehicles)
    ring_pos = (np.arange(vehicles) * spacing + offsets) % length  # of each vehicle's front
    # Turn the ring so that no vehicle straddles an edge's start (SUMO inserts a vehicle whole on its lane).
    for shift in np.arange(0.0, spacing, 0.05):
        pos = (ring_pos + shift) % length
        if not any(bool(np.any((pos - b) % length < VEHICLE_LENGTH + 0.05)) for b in (0.0, half)):
            ring_pos = pos
            break
    if driver == MODEL_TYPE:
        vtype = _vtype(MODEL_TYPE, "Krauss", 60.0, MODEL_ATTRIBUTES)
    elif driver in SUMO_MODELS:
        extra = idm_vtype_attributes(idm, dt) if (idm and driver == "IDM") else ""
        vtype = _vtype(driver.lower(), driver, (idm or {}).get("v0", 60.0) if driver == "IDM" and idm else 60.0,
                       extra)
    else:
        raise BayesCFError(f"driver must be {MODEL_TYPE!r} or one of {', '.join(SUMO_MODELS)}, got {driver!r}")
    tid = MODEL_TYPE if driver == MODEL_TYPE else driver.lower()
    rows, order = [], []
    for i in np.argsort(-ring_pos):  # the frontmost vehicle first: SUMO inserts in file order
        pos = float(ring_pos[i])
        edge, lane_pos = ("top", pos) if pos < half else ("bottom", pos - half)
        seq = ["top", "bottom"] if edge == "top" else ["bottom", "top"]
        rows.append(f'<vehicle id="v{i:03d}" type="{tid}" depart="0" departPos="{lane_pos:.6f}" departSpeed="0" '
                    f'departLane="0"{_placed(tid)}><route edges="{" ".join(seq * laps)}"/></vehicle>')
        order.append(f"v{i:03d}")
    routes = folder / "routes.rou.xml"
    routes.write_text(f"<routes>\n{vtype}\n" + "\n".join(rows) + "\n</routes>\n")
    return Scenario("ring", folder, net, routes, dt, duration,
                    info={"vehicles": int(vehicles), "length": float(length), "seed": int(seed), "jitter": jitter,
                          "speed_limit": speed_limit, "driver": driver,
                          "start_ring_position": {f"v{i:03d}": float(ring_pos[i]) for i in range(vehicles)}},
                    order=sorted(order), at_start=int(vehicles))


def platoon(folder, leader_speed, vehicles: int = 100, duration: float = 1000.0, dt: float = 0.2,
            gap: float = 20.0, seed: int = 0) -> Scenario:
    """A straight single-lane road: the leader ``lead`` driven along ``leader_speed(t)`` and ``vehicles``
    followers ``f001 ...`` behind it, every one at gap ``gap`` and the leader's starting speed."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if vehicles < 1:
        raise BayesCFError(f"--vehicles must be at least 1, got {vehicles}")
    t = np.arange(int(round(duration / dt)) + 1) * dt
    v = np.asarray(leader_speed(t), float)
    travel = float(np.sum(0.5 * (v[1:] + v[:-1]) * dt))
    head = vehicles * (gap + VEHICLE_LENGTH) + 50.0
    total = head + travel + 200.0
    nodes = f'<node id="a" x="0" y="0"/>\n<node id="b" x="{total:.3f}" y="0"/>'
    edges = '<edge id="road" from="a" to="b" numLanes="1" speed="50"/>'
    net = _netconvert(folder, nodes, edges)
    v0 = float(v[0])
    rows = [_vtype("leader", "Krauss", 60.0, 'minGap="0" accel="5" decel="9" emergencyDecel="9"'),
            _vtype(MODEL_TYPE, "Krauss", 60.0, MODEL_ATTRIBUTES)]
    rows.append(f'<vehicle id="lead" type="leader" depart="0" departPos="{head:.6f}" departSpeed="{v0:.10g}" '
                f'route="r"{_placed(MODEL_TYPE)}/>')
    order = ["lead"]
    for i in range(1, vehicles + 1):
        vid = f"f{i:03d}"
        rows.append(f'<vehicle id="{vid}" type="{MODEL_TYPE}" depart="0" '
                    f'departPos="{head - i * (gap + VEHICLE_LENGTH):.6f}" departSpeed="{v0:.10g}" route="r"'
                    f'{_placed(MODEL_TYPE)}/>')
        order.append(vid)
    routes = folder / "routes.rou.xml"
    routes.write_text('<routes>\n<route id="r" edges="road"/>\n' + "\n".join(rows) + "\n</routes>\n")
    return Scenario("platoon", folder, net, routes, dt, duration, leader="lead", leader_speed=leader_speed,
                    order=order, info={"vehicles": int(vehicles), "gap": float(gap), "seed": int(seed),
                                       "road_length": total}, at_start=int(vehicles) + 1)


def highway(folder, vehicles: int = 1000, lanes: int = 3, duration: float = 60.0, dt: float = 0.2,
            share: float = 1.0, spacing: float = 40.0, seed: int = 0) -> Scenario:
    """A straight road of ``lanes`` lanes holding ``vehicles`` vehicles from the start, ``spacing`` m apart in
    each lane at 20 m/s, a share ``share`` of them the model's and the rest SUMO's IDM, lane changing on: a
    load test of the coupling (``benchmarks/sumo_study.py speed``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    per_lane = int(math.ceil(vehicles / lanes))
    start = per_lane * spacing + 50.0
    total = start + duration * 40.0 + 200.0
    net = _netconvert(folder, f'<node id="a" x="0" y="0"/>\n<node id="b" x="{total:.1f}" y="0"/>',
                      f'<edge id="road" from="a" to="b" numLanes="{lanes}" speed="33.33"/>')
    rng = np.random.default_rng([int(seed), 0x4157])
    rows = ['<routes>', _vtype(MODEL_TYPE, "Krauss", 60.0, MODEL_ATTRIBUTES),
            _vtype("idm", "IDM", 60.0), '<route id="r" edges="road"/>']
    mine = rng.random(vehicles) < share
    entries = sorted(((start - (i // lanes) * spacing, i % lanes, i) for i in range(vehicles)), reverse=True)
    for pos, lane, i in entries:
        rows.append(f'<vehicle id="h{i:05d}" type="{MODEL_TYPE if mine[i] else "idm"}" depart="0" route="r" '
                    f'departPos="{pos:.2f}" departLane="{lane}" departSpeed="20"{_placed(MODEL_TYPE if mine[i] else "")}/>')
    routes = folder / "routes.rou.xml"
    routes.write_text("\n".join(rows + ["</routes>"]) + "\n")
    return Scenario("highway", folder, net, routes, dt, duration,
                    info={"vehicles": int(vehicles), "lanes": int(lanes), "share": float(share), "seed": int(seed)},
                    at_start=int(vehicles))


def merge(folder, share: float = 0.5, duration: float = 600.0, dt: float = 0.2, main_flow: float = 2400.0,
          ramp_flow: float = 500.0, seed: int = 0) -> Scenario:
    """A two-lane road (1,500 m) with an on-ramp joining at 600 m through a 200 m acceleration lane;
    ``main_flow`` and ``ramp_flow`` vehicles per hour, a share ``share`` of them driven by the model and the
    rest by SUMO's IDM (default parameters)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not 0.0 <= share <= 1.0:
        raise BayesCFError(f"--share must be in [0, 1], got {share}")
    nodes = ('<node id="w" x="0" y="0"/>\n<node id="m" x="600" y="0"/>\n<node id="e" x="800" y="0"/>\n'
             '<node id="end" x="1500" y="0"/>\n<node id="r" x="300" y="-60"/>')
    edges = ('<edge id="main_in" from="w" to="m" numLanes="2" speed="27.78"/>\n'
             '<edge id="ramp" from="r" to="m" numLanes="1" speed="22.22"/>\n'
             '<edge id="accel" from="m" to="e" numLanes="3" speed="27.78"/>\n'
             '<edge id="main_out" from="e" to="end" numLanes="2" speed="27.78"/>')
    # the ramp's lane becomes the acceleration lane (lane 0 of "accel"), which ends after 200 m
    (folder / "net.con.xml").write_text(
        "<connections>\n"
        '<connection from="ramp" to="accel" fromLane="0" toLane="0"/>\n'
        '<connection from="main_in" to="accel" fromLane="0" toLane="1"/>\n'
        '<connection from="main_in" to="accel" fromLane="1" toLane="2"/>\n'
        '<connection from="accel" to="main_out" fromLane="1" toLane="0"/>\n'
        '<connection from="accel" to="main_out" fromLane="2" toLane="1"/>\n'
        "</connections>\n")
    net = _netconvert(folder, nodes, edges, ("-x", str(folder / "net.con.xml")))
    types = [_vtype(MODEL_TYPE, "Krauss", 60.0, f'{MODEL_ATTRIBUTES} probability="{share:.6g}"'),
             _vtype("idm", "IDM", 60.0, f'probability="{1.0 - share:.6g}"')]
    end = f"{duration:.10g}"
    rows = ['<routes>', '<vTypeDistribution id="mix">', *types, '</vTypeDistribution>',
            '<route id="main" edges="main_in accel main_out"/>', '<route id="onramp" edges="ramp accel main_out"/>',
            f'<flow id="main" type="mix" route="main" begin="0" end="{end}" vehsPerHour="{main_flow:g}" '
            'departLane="best" departSpeed="max"/>',
            f'<flow id="ramp" type="mix" route="onramp" begin="0" end="{end}" vehsPerHour="{ramp_flow:g}" '
            'departLane="best" departSpeed="max"/>', '</routes>']
    routes = folder / "routes.rou.xml"
    routes.write_text("\n".join(rows) + "\n")
    return Scenario("merge", folder, net, routes, dt, duration,
                    info={"share": float(share), "main_flow": main_flow, "ramp_flow": ramp_flow, "seed": int(seed),
                          "measure_at": {"edge": "main_out", "pos": 400.0}})
