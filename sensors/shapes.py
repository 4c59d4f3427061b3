"""Actors as unions of yaw-oriented boxes ("parts") with a colour role per face.

Every class has a template of parts in the actor's own frame, as fractions of its length, width and
height (x forward from the box centre, z up from the ground). Roles name what a face shows (body paint,
glass, tyre, head and tail lights, skin, clothes, cone orange, barrier stripes); each actor's body and
clothes colours come from a hash of the scene seed and its id, so they vary per actor and are stable
over a route. Because every shape is a union of boxes, an independent ray-box intersection reproduces
the rasteriser's depth exactly.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from sim.types import ActorArray, ActorKind


class Role(enum.IntEnum):
    BODY = 0
    BODY2 = 1
    GLASS = 2
    TYRE = 3
    HEADLIGHT = 4
    TAILLIGHT = 5
    SKIN = 6
    SHIRT = 7
    TROUSERS = 8
    HAIR = 9
    ORANGE = 10
    WHITE = 11
    RED = 12
    DARK = 13
    METAL = 14
    BEACON_RED = 15
    BEACON_BLUE = 16
    LAMP = 17


N_ROLES = len(Role)
# Face order: +x front, -x back, +y left, -y right, +z top, -z bottom.
FRONT, BACK, LEFT, RIGHT, TOP, BOTTOM = range(6)

# Fixed colours (linear 0..1 RGB) of roles that do not vary per actor.
FIXED_COLOUR = {
    Role.GLASS: (0.10, 0.14, 0.20),
    Role.TYRE: (0.05, 0.05, 0.05),
    Role.HEADLIGHT: (0.95, 0.95, 0.85),
    Role.TAILLIGHT: (0.85, 0.04, 0.04),
    Role.HAIR: (0.12, 0.08, 0.05),
    Role.ORANGE: (1.00, 0.40, 0.02),
    Role.WHITE: (0.95, 0.95, 0.95),
    Role.RED: (0.85, 0.05, 0.05),
    Role.DARK: (0.12, 0.12, 0.13),
    Role.METAL: (0.45, 0.45, 0.48),
    Role.BEACON_RED: (1.00, 0.10, 0.10),
    Role.BEACON_BLUE: (0.10, 0.25, 1.00),
    Role.LAMP: (1.00, 0.92, 0.70),
}
# Roles that glow at night (their colour ignores the scene light); beacons glow whenever lit.
EMISSIVE_AT_NIGHT = (Role.HEADLIGHT, Role.TAILLIGHT, Role.LAMP)
BEACONS = (Role.BEACON_RED, Role.BEACON_BLUE)

CAR_PAINT = np.array(
    [
        (0.80, 0.80, 0.82),
        (0.08, 0.08, 0.09),
        (0.45, 0.46, 0.48),
        (0.60, 0.05, 0.05),
        (0.05, 0.15, 0.45),
        (0.90, 0.90, 0.88),
        (0.20, 0.30, 0.20),
        (0.55, 0.40, 0.20),
        (0.25, 0.25, 0.30),
        (0.75, 0.60, 0.10),
    ]
)
TRUCK_CARGO = np.array([(0.85, 0.85, 0.85), (0.60, 0.62, 0.65), (0.20, 0.35, 0.60), (0.70, 0.20, 0.15)])
BUS_PAINT = np.array([(0.95, 0.75, 0.05), (0.75, 0.10, 0.10), (0.10, 0.35, 0.70), (0.92, 0.92, 0.92)])
SKIN = np.array([(0.95, 0.80, 0.65), (0.80, 0.60, 0.45), (0.55, 0.38, 0.25), (0.35, 0.22, 0.15)])
SHIRT = np.array(
    [(0.80, 0.10, 0.10), (0.10, 0.30, 0.80), (0.10, 0.60, 0.20), (0.90, 0.85, 0.20), (0.95, 0.95, 0.95),
     (0.15, 0.15, 0.15), (0.60, 0.20, 0.60), (1.00, 0.50, 0.10)]
)  # fmt: skip
TROUSERS = np.array([(0.10, 0.12, 0.25), (0.15, 0.15, 0.15), (0.40, 0.35, 0.30), (0.25, 0.30, 0.45)])
EMERGENCY_PAINT = np.array([(0.97, 0.97, 0.97), (0.92, 0.93, 0.95)])


def _p(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, *roles: Role) -> list[float]:
    """One part from its extent in fractions of (l, w, h): x, y from the centre (-0.5..0.5), z from the
    ground (0..1); roles: one for all faces or six (front, back, left, right, top, bottom)."""
    faces = list(roles) * 6 if len(roles) == 1 else list(roles)
    return [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, (x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2, *faces]


B, G, T, H, L = Role.BODY, Role.GLASS, Role.TYRE, Role.HEADLIGHT, Role.TAILLIGHT


def _wheels(xs: tuple[float, ...], radius: float, y_in: float, y_out: float) -> list[list[float]]:
    return [
        _p(x - radius, x + radius, sy * y_in, sy * y_out, 0.0, 2 * radius, T) for x in xs for sy in (1, -1)
    ]


def _lights(front: float, back: float, y: float, half: float, z0: float, z1: float) -> list[list[float]]:
    out = []
    for sy in (1, -1):
        out.append(_p(front, front + 0.006, sy * y - half, sy * y + half, z0, z1, H))
        out.append(_p(back - 0.006, back, sy * y - half, sy * y + half, z0, z1, L))
    return out


def _rider(x: float, torso: Role, head: Role) -> list[list[float]]:
    s, tr = Role.SHIRT, Role.TROUSERS
    return [
        _p(x - 0.06, x + 0.12, -0.32, 0.32, 0.30, 0.56, tr),
        _p(x - 0.10, x + 0.08, -0.38, 0.38, 0.56, 0.86, torso),
        _p(x + 0.08, x + 0.26, -0.40, 0.40, 0.66, 0.74, s),
        _p(x - 0.06, x + 0.06, -0.20, 0.20, 0.87, 1.00, head),
    ]


_G_FRONT = (G, G, G, G, B, B)
TEMPLATES: dict[ActorKind, list[list[float]]] = {
    ActorKind.CAR: [
        _p(-0.5, 0.5, -0.5, 0.5, 0.14, 0.55, B),
        _p(-0.30, 0.20, -0.44, 0.44, 0.55, 1.0, *_G_FRONT),
        *_wheels((-0.32, 0.32), 0.075, 0.38, 0.50),
        *_lights(0.5, -0.5, 0.33, 0.09, 0.36, 0.47),
        _p(0.5, 0.506, -0.22, 0.22, 0.20, 0.32, Role.DARK),
    ],
    ActorKind.TRUCK: [
        _p(0.24, 0.5, -0.5, 0.5, 0.10, 0.55, B),
        _p(0.24, 0.48, -0.48, 0.48, 0.55, 0.88, G, B, B, B, B, B),
        _p(-0.5, 0.21, -0.5, 0.5, 0.16, 1.0, Role.BODY2),
        _p(-0.5, 0.5, -0.42, 0.42, 0.08, 0.16, Role.DARK),
        *_wheels((-0.38, -0.26, 0.36), 0.06, 0.30, 0.48),
        *_lights(0.5, -0.5, 0.38, 0.07, 0.16, 0.24),
    ],
    ActorKind.BUS: [
        _p(-0.5, 0.5, -0.5, 0.5, 0.10, 1.0, B),
        _p(-0.46, 0.47, -0.505, 0.505, 0.45, 0.82, G),
        _p(0.5, 0.505, -0.44, 0.44, 0.32, 0.90, G),
        *_wheels((-0.30, 0.36), 0.045, 0.32, 0.49),
        *_lights(0.505, -0.5, 0.38, 0.06, 0.14, 0.22),
    ],
    ActorKind.BICYCLE: [
        _p(0.12, 0.48, -0.08, 0.08, 0.0, 0.38, T),
        _p(-0.48, -0.12, -0.08, 0.08, 0.0, 0.38, T),
        _p(-0.25, 0.30, -0.07, 0.07, 0.22, 0.38, B),
        *_rider(-0.10, Role.SHIRT, Role.SKIN),
    ],
    ActorKind.MOTORCYCLE: [
        _p(0.18, 0.48, -0.10, 0.10, 0.0, 0.40, T),
        _p(-0.48, -0.18, -0.10, 0.10, 0.0, 0.40, T),
        _p(-0.32, 0.36, -0.30, 0.30, 0.25, 0.55, B),
        _p(0.36, 0.40, -0.12, 0.12, 0.45, 0.53, H),
        _p(-0.36, -0.32, -0.10, 0.10, 0.42, 0.50, L),
        *_rider(-0.15, Role.SHIRT, Role.BODY2),
    ],
    ActorKind.PEDESTRIAN: [
        _p(-0.20, 0.20, 0.06, 0.42, 0.0, 0.48, Role.TROUSERS),
        _p(-0.20, 0.20, -0.42, -0.06, 0.0, 0.48, Role.TROUSERS),
        _p(-0.24, 0.24, -0.5, 0.5, 0.48, 0.83, Role.SHIRT),
        _p(
            -0.20,
            0.20,
            -0.22,
            0.22,
            0.85,
            1.0,
            Role.SKIN,
            Role.HAIR,
            Role.SKIN,
            Role.SKIN,
            Role.HAIR,
            Role.SKIN,
        ),
    ],
    ActorKind.EMERGENCY: [
        _p(-0.5, 0.5, -0.5, 0.5, 0.12, 0.86, B),
        _p(0.5, 0.506, -0.43, 0.43, 0.50, 0.80, G),
        _p(-0.48, 0.48, -0.506, 0.506, 0.36, 0.46, Role.RED),
        _p(0.10, 0.30, 0.0, 0.40, 0.86, 0.96, Role.BEACON_RED),
        _p(0.10, 0.30, -0.40, 0.0, 0.86, 0.96, Role.BEACON_BLUE),
        *_wheels((-0.32, 0.32), 0.07, 0.38, 0.50),
        *_lights(0.506, -0.5, 0.34, 0.08, 0.30, 0.40),
    ],
    ActorKind.CONE: [
        _p(-0.5, 0.5, -0.5, 0.5, 0.0, 0.06, Role.ORANGE),
        _p(-0.34, 0.34, -0.34, 0.34, 0.06, 0.36, Role.ORANGE),
        _p(-0.26, 0.26, -0.26, 0.26, 0.36, 0.58, Role.WHITE),
        _p(-0.18, 0.18, -0.18, 0.18, 0.58, 0.82, Role.ORANGE),
        _p(-0.10, 0.10, -0.10, 0.10, 0.82, 1.0, Role.ORANGE),
    ],
    ActorKind.BARRIER: [
        _p(-0.5, 0.5, 0.30, 0.50, 0.0, 0.45, Role.METAL),
        _p(-0.5, 0.5, -0.50, -0.30, 0.0, 0.45, Role.METAL),
        *[
            _p(-0.12, 0.12, y, y + 0.25, 0.45, 1.0, Role.RED if k % 2 == 0 else Role.WHITE)
            for k, y in enumerate((-0.5, -0.25, 0.0, 0.25))
        ],
    ],
}
TEMPLATES[ActorKind.STATIC] = TEMPLATES[ActorKind.CAR]
LAMP_POST = [_p(-0.5, 0.5, -0.5, 0.5, 0.0, 0.93, Role.METAL), _p(-0.8, 0.8, -0.8, 0.8, 0.93, 1.0, Role.LAMP)]
LAMP_SIZE = (0.18, 0.18, 6.0)

N_KINDS = len(ActorKind)
_ALL = [TEMPLATES[ActorKind(k)] for k in range(N_KINDS)]
TEMPLATE_START = np.cumsum([0] + [len(t) for t in _ALL])[:-1]
TEMPLATE_COUNT = np.array([len(t) for t in _ALL])
_FLAT = np.array([row for t in _ALL for row in t], dtype=np.float64)
TEMPLATE_GEOM = _FLAT[:, :6]
TEMPLATE_ROLES = _FLAT[:, 6:].astype(np.int64)


@dataclass(frozen=True)
class Parts:
    """Boxes of all actors: centre (B, 3) world, yaw (B,), half (B, 3) half sizes, roles (B, 6) colour
    role per face, owner (B,) index into the ActorArray (-1 scenery)."""

    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    roles: np.ndarray
    owner: np.ndarray

    def __len__(self) -> int:
        return len(self.yaw)

    def take(self, order: np.ndarray) -> Parts:
        """The parts in another order (front to back saves the rasteriser overdraw)."""
        return Parts(
            self.centre[order], self.yaw[order], self.half[order], self.roles[order], self.owner[order]
        )


def actor_parts(actors: ActorArray, mask: np.ndarray | None = None) -> Parts:
    """Expand actors (optionally a boolean subset; owners stay indices into `actors`) into parts."""
    idx = np.flatnonzero(actors.valid if mask is None else (actors.valid & mask))
    kinds = actors.kind[idx].astype(np.int64)
    counts = TEMPLATE_COUNT[kinds]
    owner = np.repeat(idx, counts)
    first = np.repeat(TEMPLATE_START[kinds], counts)
    offset = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    rows = first + offset
    geom = TEMPLATE_GEOM[rows]
    lwh = actors.lwh[owner]
    yaw = actors.yaw[owner]
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = geom[:, 0] * lwh[:, 0], geom[:, 1] * lwh[:, 1]
    bottom = actors.xyz[owner, 2] - lwh[:, 2] / 2
    centre = np.stack(
        [
            actors.xyz[owner, 0] + c * lx - s * ly,
            actors.xyz[owner, 1] + s * lx + c * ly,
            bottom + geom[:, 2] * lwh[:, 2],
        ],
        axis=1,
    )
    half = geom[:, 3:6] * lwh
    return Parts(centre, yaw, half, TEMPLATE_ROLES[rows], owner.astype(np.int64))


def lamp_parts(lamps: np.ndarray) -> Parts:
    """Street lamp posts at (L, 2) ground positions (owner -1)."""
    n = len(lamps)
    geom = np.array([row[:6] for row in LAMP_POST])
    roles = np.array([row[6:] for row in LAMP_POST], dtype=np.int64)
    size = np.array(LAMP_SIZE)
    centre = np.zeros((n * len(geom), 3))
    centre[:, :2] = np.repeat(lamps, len(geom), axis=0)
    centre[:, 2] = np.tile(geom[:, 2] * size[2], n)
    half = np.tile(geom[:, 3:6] * size, (n, 1))
    return Parts(
        centre, np.zeros(len(centre)), half, np.tile(roles, (n, 1)), np.full(len(centre), -1, dtype=np.int64)
    )


def concat_parts(*parts: Parts) -> Parts:
    return Parts(
        np.concatenate([p.centre for p in parts]).reshape(-1, 3),
        np.concatenate([p.yaw for p in parts]),
        np.concatenate([p.half for p in parts]).reshape(-1, 3),
        np.concatenate([p.roles for p in parts]).reshape(-1, 6),
        np.concatenate([p.owner for p in parts]),
    )


def _splitmix(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)).astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _mixed_ids(seed: int, ids: np.ndarray) -> np.ndarray:
    base = _splitmix(np.array([seed & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64))[0]
    return _splitmix(ids.astype(np.uint64) ^ base)


def _salt_bits(salt: int) -> np.uint64:
    return np.uint64(salt * 0x632BE59BD9B4E019 & 0xFFFFFFFFFFFFFFFF)


def actor_hash(seed: int, ids: np.ndarray, salt: int) -> np.ndarray:
    """(N,) uint64 stable pseudo-random numbers per (seed, actor id, salt)."""
    with np.errstate(over="ignore"):
        return _splitmix(_mixed_ids(seed, ids) ^ _salt_bits(salt))


def _fixed_table() -> np.ndarray:
    table = np.zeros((N_ROLES, 3))
    for role, colour in FIXED_COLOUR.items():
        table[role] = colour
    return table


# (N_ROLES, 3) FIXED_COLOUR by role, zero for the roles that vary per actor
FIXED_TABLE = _fixed_table()
# role_colours' draws, one salt each
_SALTS = np.array([_salt_bits(salt) for salt in range(1, 9)], dtype=np.uint64)


def role_colours(actors: ActorArray, seed: int) -> np.ndarray:
    """(N, N_ROLES, 3) linear colours of every role for every actor, drawn from the seed per actor id."""
    n = len(actors)
    out = np.repeat(FIXED_TABLE[None], n, axis=0)
    with np.errstate(over="ignore"):
        # actor_hash for salts 1..8 at once
        hashes = _splitmix(_mixed_ids(seed, actors.id)[None, :] ^ _SALTS[:, None])

    def pick(palette: np.ndarray, salt: int) -> np.ndarray:
        return palette[(hashes[salt - 1] % np.uint64(len(palette))).astype(np.int64)]

    kind = actors.kind.astype(np.int64)
    body = pick(CAR_PAINT, 1)
    body = np.where((kind == ActorKind.BUS)[:, None], pick(BUS_PAINT, 2), body)
    body = np.where((kind == ActorKind.EMERGENCY)[:, None], pick(EMERGENCY_PAINT, 3), body)
    out[:, Role.BODY] = body
    out[:, Role.BODY2] = np.where(
        (kind == ActorKind.TRUCK)[:, None], pick(TRUCK_CARGO, 4), pick(CAR_PAINT, 5)
    )
    out[:, Role.SKIN] = pick(SKIN, 6)
    out[:, Role.SHIRT] = pick(SHIRT, 7)
    out[:, Role.TROUSERS] = pick(TROUSERS, 8)
    return out
