"""Seeded scenario families: the same ``(family, seed, index)`` always gives the same scenario.

Four families exercise the avoidance regimes:

- ``small-hole``: low obstacles (below the arms, hit only by platforms) of varied size and distance
  in the path of one or more platforms: the internal-reconfiguration regime, straddling the
  feasibility test's boundary.
- ``large-obstacle``: tall obstacles (they also hit the arms and the object) in the formation's path,
  which force a whole-formation detour.
- ``corridor``: two walls, low or tall, leaving a passage narrower than the formation's footprint.
- ``clutter``: random fields of mixed cylinders, boxes and convex polygons, low and tall, some moving.

Every family varies the team size (N in 2..6), the link lengths, the initial postures and the travel
direction. Generation works in the *travel frame* (along-track ``a``, cross-track ``c``) and rotates
the result by the heading, so nothing depends on travelling along +x:

1. end-effectors on the rim of the object (a disc of radius ``object_radius`` around p_c),
2. per robot an arm posture (alpha, beta) with ``X >= MIN_X`` and phi = heading, the platform at
   ``p^e_i - R(phi) (X_i, Y_i)``, re-drawn until platforms are ``PLATFORM_GAP`` apart,
3. obstacles placed ahead of the formation (never touching it at t = 0).

The random stream is ``numpy.random.default_rng(SeedSequence([family_id, seed, index]))``.
Scenarios are plain dictionaries in the scenario-file (TOML) layout of :mod:`npd_mpc.scenario`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ConfigurationError, ScenarioError

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import Scenario

#: Family name -> the integer that seeds its random stream (never renumber: it fixes the scenarios).
FAMILY_IDS: dict[str, int] = {"small-hole": 1, "large-obstacle": 2, "corridor": 3, "clutter": 4}
#: The families, in a fixed order.
FAMILIES: tuple[str, ...] = tuple(FAMILY_IDS)

PLATFORM_RADIUS = 0.35  # [m]
PLATFORM_HEIGHT = 0.3  # [m]
ARM_HEIGHT = 0.6  # [m]
LINK_RADIUS = 0.05  # [m]
OBJECT_BOTTOM = 0.5  # [m]
OBJECT_TOP = 0.8  # [m]
#: Smallest body-frame X_i of a generated posture [m] (keeps clear of the X = 0 singularity).
MIN_X = 0.5  # [m]
#: Free space between two platforms at t = 0 [m].
PLATFORM_GAP = 0.5  # [m]
#: Highest top of a "low" obstacle [m]: below the arm links (arm_height - link_radius).
LOW_TOP = 0.25  # [m]
DT = 0.01  # [s]
CONTROL_PERIOD = 0.05  # [s]
MAX_DURATION = 40.0  # [s]


@dataclass(frozen=True)
class GeneratedScenario:
    """One scenario of a family.

    Attributes
    ----------
    family, seed, index: what generated it (the same triple always gives the same scenario).
    data: the scenario in the scenario-file layout (``name``, ``duration``, ``team``, ``command``,
        ``obstacles``, ``strategy``); ``Scenario.model_validate(data)`` accepts it.
    params: descriptors for the report: ``n_robots``, ``heading`` [rad], ``speed`` [m/s],
        ``n_obstacles``, ``n_moving``, ``obstacle_size`` [m] (family-specific: radius or half-size
        of the nearest obstacle; for a corridor, how much narrower it is than the footprint),
        ``obstacle_distance`` [m] (along-track gap between the formation's front and the first
        obstacle), ``obstacle_height`` [m], ``footprint_width`` [m].
    """

    family: str
    seed: int
    index: int
    data: dict[str, Any]
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def scenario_id(self) -> str:
        """``<family>-s<seed>-<index>``, unique within a batch."""
        return scenario_id(self.family, self.seed, self.index)

    def scenario(self) -> Scenario:
        """The validated :class:`~npd_mpc.scenario.Scenario`."""
        from .scenario import scenario_from_dict

        return scenario_from_dict(self.data, self.scenario_id)

    def to_toml(self) -> str:
        """The scenario as the text of an ordinary scenario file."""
        return self.scenario().to_toml()


def scenario_id(family: str, seed: int, index: int) -> str:
    """The identifier of scenario ``index`` of ``family`` under ``seed``."""
    return f"{family}-s{seed}-{index:04d}"


def parse_families(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"all"``, one name or a comma list (or a sequence of names) -> the family names."""
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise ConfigurationError(f"no scenario family given; choose from all, {', '.join(FAMILIES)}")
    if "all" in names:
        return FAMILIES
    bad = [n for n in names if n not in FAMILY_IDS]
    if bad:
        raise ConfigurationError(
            f"unknown scenario family {bad[0]!r}; choose from all, {', '.join(FAMILIES)} "
            "(a comma list mixes families)"
        )
    return tuple(dict.fromkeys(names))


def generate(family: str, seed: int, index: int, *, duration: float | None = None
             ) -> GeneratedScenario:
    """Scenario ``index`` of ``family`` under ``seed``; ``duration`` [s] overrides the default
    (long enough to pass every obstacle at the commanded speed, at most ``MAX_DURATION``)."""
    if family not in FAMILY_IDS:
        parse_families(family)  # raises the one-line error
    if seed < 0 or index < 0:
        raise ConfigurationError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ConfigurationError(f"duration must be a finite number of seconds > 0, got {duration}")
    rng = np.random.default_rng(np.random.SeedSequence([FAMILY_IDS[family], seed, index]))
    formation = _formation(rng)
    obstacles, params, travel = _OBSTACLE_MAKERS[family](rng, formation)
    speed = formation.speed
    auto = min(MAX_DURATION, max(5.0, math.ceil(2.0 * travel / speed) / 2.0))
    dur = float(duration) if duration is not None else auto
    heading = formation.heading
    vel = [speed * math.cos(heading), speed * math.sin(heading)]
    data: dict[str, Any] = {
        "name": scenario_id(family, seed, index),
        "duration": dur,
        "dt": DT,
        "control_period": CONTROL_PERIOD,
        "team": {
            "link_lengths": [[round(a, 4), round(b, 4)] for a, b in formation.links],
            "q0": [[float(v) for v in row] for row in formation.q0],
            "platform_radius": PLATFORM_RADIUS,
            "platform_height": PLATFORM_HEIGHT,
            "arm_height": ARM_HEIGHT,
            "link_radius": LINK_RADIUS,
            "object_radius": formation.object_radius,
            "object_bottom": OBJECT_BOTTOM,
            "object_top": OBJECT_TOP,
        },
        "command": {"velocity": vel},
        "obstacles": [_to_world(o, formation) for o in obstacles],
        "strategy": {"kind": "auto"},
    }
    params.update(
        n_robots=formation.n,
        heading=heading,
        speed=speed,
        n_obstacles=len(obstacles),
        n_moving=sum(1 for o in obstacles if "v_local" in o),
        footprint_width=formation.width,
    )
    return GeneratedScenario(family, int(seed), int(index), data,
                             {k: _plain(v) for k, v in params.items()})


def generate_batch(families: str | Sequence[str], count: int, seed: int, *,
                   duration: float | None = None) -> list[GeneratedScenario]:
    """``count`` scenarios in all, dealt round-robin over ``families`` (family k gets indices
    0, 1, ... of its own stream), so a larger count extends a smaller one."""
    fams = parse_families(families)
    if count < 1:
        raise ConfigurationError(f"count must be >= 1 scenario, got {count}")
    return [generate(fams[k % len(fams)], seed, k // len(fams), duration=duration)
            for k in range(count)]


def write_scenarios(scenarios: Iterable[GeneratedScenario], directory: str | Path) -> list[Path]:
    """Write each scenario as ``<directory>/<scenario_id>.toml`` (the id reduced to a safe file
    name: nothing is written outside ``directory``); returns the paths."""
    from .outputs import safe_file_name

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in scenarios:
        p = out / f"{safe_file_name(s.scenario_id, 'scenario id')}.toml"
        p.write_text(s.to_toml())
        paths.append(p)
    return paths


# ------------------------------------------------------------------------------- the formation
@dataclass
class _Formation:
    n: int
    heading: float  # [rad]
    speed: float  # [m/s]
    origin: np.ndarray  # p_c at t = 0 in the world [m]
    object_radius: float  # [m]
    links: list[tuple[float, float]]
    platforms: np.ndarray  # (N, 2) platform centres in the travel frame (a, c) [m]
    q0: np.ndarray  # (N, 5) world configuration

    @property
    def front(self) -> float:
        """Foremost along-track point of any body (platform discs, the object) [m]."""
        return float(max(self.platforms[:, 0].max() + PLATFORM_RADIUS, self.object_radius))

    @property
    def platform_front(self) -> float:
        return float(self.platforms[:, 0].max() + PLATFORM_RADIUS)

    @property
    def rear(self) -> float:
        return float(self.platforms[:, 0].min() - PLATFORM_RADIUS)

    @property
    def lateral(self) -> tuple[float, float]:
        """Cross-track extent (min, max) of the platforms and the object [m]."""
        lo = min(self.platforms[:, 1].min() - PLATFORM_RADIUS, -self.object_radius)
        hi = max(self.platforms[:, 1].max() + PLATFORM_RADIUS, self.object_radius)
        return float(lo), float(hi)

    @property
    def width(self) -> float:
        lo, hi = self.lateral
        return hi - lo


def _formation(rng: np.random.Generator, attempts: int = 200) -> _Formation:
    n = int(rng.integers(2, 7))
    heading = float(rng.uniform(-math.pi, math.pi))
    speed = float(rng.uniform(0.5, 1.0))
    origin = rng.uniform(-3.0, 3.0, size=2)
    r_obj = round(0.45 + 0.12 * max(0, n - 3), 3)
    links = [(float(rng.uniform(0.8, 1.2)), float(rng.uniform(0.6, 1.0))) for _ in range(n)]
    links = [(round(a, 4), round(b, 4)) for a, b in links]
    theta0 = rng.uniform(0.0, 2.0 * math.pi)
    angles = theta0 + 2.0 * math.pi * np.arange(n) / n + rng.uniform(-0.15, 0.15, size=n) * (2 * math.pi / n)
    ee = r_obj * np.column_stack([np.cos(angles), np.sin(angles)])  # travel frame
    ee -= ee.mean(axis=0)  # p_c (the end-effectors' centroid) at the origin exactly
    for _ in range(attempts):
        plats: list[np.ndarray] = []
        postures: list[tuple[float, float]] = []
        for i in range(n):
            for _ in range(attempts):
                l1, l2 = links[i]
                alpha = float(rng.uniform(-1.1, 1.1))
                beta = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 1.6))
                X = l1 * math.cos(alpha) + l2 * math.cos(alpha + beta)
                Y = l1 * math.sin(alpha) + l2 * math.sin(alpha + beta)
                if X < MIN_X:
                    continue
                p = ee[i] - np.array([X, Y])
                if all(np.linalg.norm(p - o) > 2 * PLATFORM_RADIUS + PLATFORM_GAP for o in plats):
                    plats.append(p)
                    postures.append((alpha, beta))
                    break
            else:
                break  # robot i found no place: draw all robots again
        if len(plats) == n:
            break
    else:  # pragma: no cover - the sampling ranges make this practically impossible
        raise ScenarioError(f"could not place {n} platforms {PLATFORM_GAP} m apart; "
                            "try another seed or index")
    platforms = np.array(plats)
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    q0 = np.zeros((n, 5))
    for i in range(n):
        q0[i, :2] = origin + rot @ platforms[i]
        q0[i, 2] = heading
        q0[i, 3:] = postures[i]
    return _Formation(n, heading, speed, origin, r_obj, links, platforms, np.round(q0, 6))


# ------------------------------------------------------------------------------- the obstacles
# Obstacles are built in the travel frame as dicts with "shape", "a", "c" (centre) and shape data,
# then moved to the world by _to_world.
_Obstacles = tuple[list[dict[str, Any]], dict[str, Any], float]


def _low_height(rng: np.random.Generator) -> float:
    return round(float(rng.uniform(0.08, LOW_TOP)), 3)


def _tall_height(rng: np.random.Generator) -> float:
    return round(float(rng.uniform(1.2, 2.5)), 3)


def _small_hole(rng: np.random.Generator, f: _Formation) -> _Obstacles:
    obstacles = []
    order = rng.permutation(f.n)
    n_obs = 1 + int(rng.random() < 0.35)
    a_next = f.platform_front
    first: dict[str, Any] = {}
    for k in range(n_obs):
        j = int(order[k % f.n])
        radius = round(float(rng.uniform(0.05, 0.6)), 3)
        # 0.4 .. 12 m at 0.5 .. 1 m/s: collision times on both sides of the feasibility
        # test's T1bar + T2bar (several seconds for the default gains)
        gap = float(rng.uniform(0.4, 12.0)) if k == 0 else float(rng.uniform(1.0, 4.0))
        a = a_next + gap + radius
        c = float(f.platforms[j, 1] + rng.uniform(-0.6, 0.6) * PLATFORM_RADIUS)
        o = {"shape": "cylinder", "a": a, "c": c, "radius": radius, "height": _low_height(rng)}
        obstacles.append(o)
        a_next = a + radius
        if k == 0:
            first = {"obstacle_size": radius, "obstacle_distance": gap,
                     "obstacle_height": o["height"], "target_robot": j}
    return obstacles, first, a_next - f.rear + 1.5


def _large_obstacle(rng: np.random.Generator, f: _Formation) -> _Obstacles:
    obstacles = []
    lo, hi = f.lateral
    n_obs = 1 + int(rng.random() < 0.3)
    a_next = f.front
    first: dict[str, Any] = {}
    for k in range(n_obs):
        gap = float(rng.uniform(1.5, 7.0)) if k == 0 else float(rng.uniform(2.0, 5.0))
        c = float(rng.uniform(0.8 * lo, 0.8 * hi))
        height = _tall_height(rng)
        if rng.random() < 0.5:
            half = round(float(rng.uniform(0.5, 1.8)), 3)
            o: dict[str, Any] = {"shape": "cylinder", "radius": half}
            reach = half
        else:
            size = [round(float(rng.uniform(0.8, 3.0)), 3), round(float(rng.uniform(0.8, 3.0)), 3)]
            yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
            o = {"shape": "box", "size": size, "yaw": yaw}
            half = 0.5 * max(size)
            reach = 0.5 * math.hypot(*size)
        a = a_next + gap + reach
        o.update(a=a, c=c, height=height)
        obstacles.append(o)
        a_next = a + reach
        if k == 0:
            first = {"obstacle_size": half, "obstacle_distance": gap, "obstacle_height": height}
    return obstacles, first, a_next - f.rear + 3.0


def _corridor(rng: np.random.Generator, f: _Formation) -> _Obstacles:
    lo, hi = f.lateral
    width = hi - lo
    tall = bool(rng.random() < 0.5)
    passage = float(rng.uniform(0.55, 0.95)) * width
    if passage < 2 * f.object_radius + 0.2:
        tall = False  # the object could not pass tall walls: make them low (it passes above)
    passage = min(max(passage, 2 * PLATFORM_RADIUS + 0.1), 0.95 * width)
    height = _tall_height(rng) if tall else _low_height(rng)
    gap = float(rng.uniform(1.5, 5.0))
    length = float(rng.uniform(3.0, 7.0))
    thickness = 0.3
    center_c = float(rng.uniform(-0.3, 0.3))
    a = f.front + gap + 0.5 * length
    obstacles = [
        {"shape": "box", "a": a, "c": center_c + side * 0.5 * (passage + thickness),
         "size": [round(length, 3), thickness], "yaw": 0.0, "height": height}
        for side in (-1.0, 1.0)
    ]
    params = {"obstacle_size": width - passage, "obstacle_distance": gap,
              "obstacle_height": height, "corridor_width": passage}
    return obstacles, params, f.front + gap + length - f.rear + 1.5


def _clutter(rng: np.random.Generator, f: _Formation) -> _Obstacles:
    obstacles = []
    n_obs = int(rng.integers(4, 11))
    for _ in range(n_obs):
        size = float(rng.uniform(0.15, 0.8))
        a = float(f.front + 1.0 + size + rng.uniform(0.5, 11.0))
        c = float(rng.uniform(-4.0, 4.0))
        height = _low_height(rng) if rng.random() < 0.5 else _tall_height(rng)
        kind = rng.choice(["cylinder", "box", "polygon"])
        o: dict[str, Any]
        if kind == "cylinder":
            o = {"shape": "cylinder", "radius": round(size, 3)}
        elif kind == "box":
            o = {"shape": "box", "size": [round(2 * size, 3), round(float(rng.uniform(0.3, 2.0)) * size, 3)],
                 "yaw": float(rng.uniform(-math.pi, math.pi))}
        else:
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * math.pi, size=k))
            ang = ang[0] + np.linspace(0, 2 * math.pi, k, endpoint=False) + rng.uniform(-0.2, 0.2, k)
            o = {"shape": "polygon",
                 "local": [(size * math.cos(t), size * math.sin(t)) for t in np.sort(ang)]}
        o.update(a=a, c=c, height=height)
        if rng.random() < 0.3:
            v = float(rng.uniform(0.1, 0.5))
            th = float(rng.uniform(-math.pi, math.pi))
            o["v_local"] = (v * math.cos(th), v * math.sin(th))
        obstacles.append(o)
    obstacles.sort(key=lambda o: o["a"])
    first = obstacles[0]
    params = {"obstacle_size": _half_size(first), "obstacle_distance": float(first["a"] - f.front),
              "obstacle_height": first["height"]}
    return obstacles, params, max(o["a"] for o in obstacles) - f.rear + 2.0


def _half_size(o: dict[str, Any]) -> float:
    """Radius, half the longest side, or the largest vertex radius of a travel-frame obstacle."""
    if o["shape"] == "cylinder":
        return float(o["radius"])
    if o["shape"] == "box":
        return 0.5 * float(max(o["size"]))
    return float(max(math.hypot(u, v) for u, v in o["local"]))


_OBSTACLE_MAKERS = {"small-hole": _small_hole, "large-obstacle": _large_obstacle,
                    "corridor": _corridor, "clutter": _clutter}


def _to_world(o: dict[str, Any], f: _Formation) -> dict[str, Any]:
    """Travel-frame obstacle -> scenario-file obstacle table (world frame, rounded)."""
    c, s = math.cos(f.heading), math.sin(f.heading)

    def world(a: float, b: float) -> list[float]:
        return [round(float(f.origin[0] + c * a - s * b), 4),
                round(float(f.origin[1] + s * a + c * b), 4)]

    out: dict[str, Any] = {"shape": o["shape"]}
    if o["shape"] == "polygon":
        out["vertices"] = [world(o["a"] + u, o["c"] + v) for u, v in o["local"]]
    else:
        out["center"] = world(o["a"], o["c"])
    if o["shape"] == "cylinder":
        out["radius"] = o["radius"]
    if o["shape"] == "box":
        out["size"] = o["size"]
        out["yaw"] = round(math.remainder(o["yaw"] + f.heading, 2 * math.pi), 4)
    out["height"] = o["height"]
    if "v_local" in o:
        vu, vv = o["v_local"]
        out["velocity"] = [round(c * vu - s * vv, 4), round(s * vu + c * vv, 4)]
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, (np.floating, float)):
        return round(float(v), 6)
    if isinstance(v, np.integer):
        return int(v)
    return v
