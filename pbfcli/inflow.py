"""Inflow and outflow: emitters that add fluid, sinks that remove it.

An emitter is a flat inlet face (a disc or a rectangle) with a direction and a speed. Its face
holds a square lattice of the fluid spacing s (:func:`inlet_offsets`); one layer of particles on
that lattice is emitted each time the inflow has advanced one spacing, so that successive layers
are s apart along the direction, as the initial fluid's lattice is, and nothing overlaps. The
emitter's *phase* is the distance the inflow has advanced since the last layer: every solver
step adds the speed times the part of the step inside the emitter's time window, and while the
phase is at least s a layer is placed ``phase - s`` in front of the face, moving at ``speed``
along the direction, and the phase drops by s. The phase starts at s, so the first layer
appears in the first step of the window.

Flow rate: a layer of K particles every s / speed seconds, each carrying the lattice volume s^3,
is the volume flow ``Q = speed x K s^2``. A scene that asks for a ``rate`` gets
``speed = rate / (K s^2)``: the flow it asked for, whatever the face's discretisation.

Two things hold an emission back, each with one line of warning: the particle *capacity* (the
most particles a run holds at once, declared as ``simulation.capacity`` or derived from the
emitters' flow over the run; memory is allocated for it once) and a *blocked* inlet (fluid
within half a spacing of where the next layer would go: a full tank). Either way the emitter
waits with its phase held at s and emits as soon as it can. Fluid moving on with the inflow
(the jet's own layers) never blocks an inlet.

A sink is a box: every particle inside it (bounds included) at the end of a step is removed.

Order and determinism: removal keeps the survivors in their order; new layers are appended
in lattice order. The rule (what a sink removes, when a layer is due, held or emitted, and
where it goes) is computed on the host in float64 from the emitter phases, so a run resumed
from a frame (its state and its phases, saved with it) continues bit for bit.

Where the state lives: :meth:`Inflow.exchange` works on a :class:`Particles` (the state as the
rule sees it). On the host (:class:`HostParticles`: the NumPy and Numba backends) that is the
state itself. The GPU backend keeps the state on the device: a sink's removal is a stream
compaction there (a keep flag per particle, an exclusive scan, a scatter of the survivors in
their order), a blocked inlet is judged from the few particles within reach of the inlet
(:attr:`InletLayer.reach`), and an emitted layer's rows are all that go up. What comes to the
host in a step: the live count (one integer) after a sink's flags, and for a layer due the
particles near its inlet; the state itself comes only with a frame.

Cost: a scene with emitters or sinks runs its steps one at a time, never as a captured graph
(the count may change after any of them), and on a GPU waits once a step for the count where
it has a sink. A scene without them runs none of this, and its kernels have none of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError, SceneError

#: most particles an inlet face's layer may hold, and an emitter may add over a run
MAX_FACE_POINTS = 10**7
MAX_EMITTED = 2**31 - 1
#: fluid closer than this many spacings to the next layer's place blocks the inlet ...
BLOCKED_SPACINGS = 0.5
#: ... where it moves along the inflow direction slower than this fraction of the inflow speed
SLOWER_THAN = 0.5


# --------------------------------------------------------------------------- geometry

def inlet_axes(direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, u, w): the unit direction and two unit axes spanning the inlet face.

    u is d crossed with the world axis least aligned with d (the first of x, y, z on a tie),
    w = d x u; a rectangle's width runs along u and its height along w.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.zeros(3)
    axis[int(np.argmin(np.abs(d)))] = 1.0
    u = np.cross(d, axis)
    u /= np.linalg.norm(u)
    return d, u, np.cross(d, u)


def _centred(extent: float, s: float) -> np.ndarray:
    """Lattice coordinates of floor(extent / s) points (at least one) s apart, centred on 0."""
    n = max(1, int(math.floor(extent / s + 1e-6)))
    return (np.arange(n) - (n - 1) / 2.0) * s


def inlet_offsets(shape: str, spacing: float, radius: float | None, size, u, w) -> np.ndarray:
    """The inlet face's lattice [K, 3] (offsets from its centre, float64).

    A disc holds the points of the square lattice of spacing s (one on the centre) within its
    radius; a rectangle of width W and height H holds floor(W/s) x floor(H/s) points centred on
    it, as a fluid block holds its lattice.
    """
    s = spacing
    if shape == "disc":
        k = s * np.arange(-math.floor(radius / s), math.floor(radius / s) + 1)
        a, b = (g.ravel() for g in np.meshgrid(k, k, indexing="ij"))
        keep = a * a + b * b <= radius * radius * (1 + 1e-9)
        a, b = a[keep], b[keep]
    else:
        a, b = (g.ravel() for g in np.meshgrid(_centred(size[0], s), _centred(size[1], s),
                                               indexing="ij"))
    return a[:, None] * np.asarray(u)[None] + b[:, None] * np.asarray(w)[None]


# --------------------------------------------------------------------------- validation

def check_inflow(doc: dict, source: str) -> None:
    """Refuse emitters and sinks that cannot work: missing or foreign keys, a zero direction,
    a face without a lattice point, a face or a box outside the domain, a window that ends
    before it starts. One line each, naming the key."""
    if (doc["simulation"].get("solver") or {}).get("warm_start"):
        raise SceneError("simulation.solver.warm_start", True, "cannot be combined with "
                         "[[emitter]] or [[sink]] (the multipliers it carries from step to step "
                         "belong to particles that come and go)", source)
    lo, hi = np.asarray(doc["domain"]["min"]), np.asarray(doc["domain"]["max"])
    s = doc["fluid"]["spacing"]
    needs = {"disc": ("radius",), "rectangle": ("size",)}
    for i, em in enumerate(doc.get("emitter", [])):
        key = f"emitter[{i}]"
        shape = em["shape"]
        for name in needs[shape]:
            if name not in em:
                raise SceneError(f"{key}.{name}", None, f"missing; a {shape} emitter needs "
                                 f"{name}", source)
        other = "size" if shape == "disc" else "radius"
        if other in em:
            raise SceneError(f"{key}.{other}", em[other], f"not a key of a {shape} emitter "
                             f"(it takes {needs[shape][0]})", source)
        if ("speed" in em) == ("rate" in em):
            raise SceneError(f"{key}.speed", em.get("speed"), "give exactly one of speed "
                             "(m/s) and rate (m^3/s)", source)
        if float(np.linalg.norm(em["direction"])) < 1e-12:
            raise SceneError(f"{key}.direction", em["direction"], "must be a non-zero vector",
                             source)
        if "stop" in em and not em["stop"] > em["start"]:
            raise SceneError(f"{key}.stop", em["stop"], f"must be after {key}.start = "
                             f"{em['start']:g}", source)
        if shape == "disc":
            across = em["radius"] / s + 1  # (a product, not a power: it may reach inf)
            face, value, name = math.pi * across * across, em["radius"], "radius"
        else:
            face, value, name = (em["size"][0] / s + 1) * (em["size"][1] / s + 1), em["size"], \
                "size"
        if not face <= MAX_FACE_POINTS:
            raise SceneError(f"{key}.{name}", value, f"an inlet of about {face:.3g} particles "
                             f"a layer at fluid.spacing = {s:g}; at most {MAX_FACE_POINTS:,}",
                             source)
        d, u, w = inlet_axes(em["direction"])
        offsets = inlet_offsets(shape, s, em.get("radius"), em.get("size"), u, w)
        if shape == "disc" and em["radius"] < s / 2:
            raise SceneError(f"{key}.radius", em["radius"], f"at least half the fluid "
                             f"spacing ({s / 2:g} m), so that the inlet holds a particle",
                             source)
        if shape == "rectangle" and min(em["size"]) < s:
            raise SceneError(f"{key}.size", em["size"], f"each side at least the fluid "
                             f"spacing ({s:g} m), so that the inlet holds a particle", source)
        sites = np.asarray(em["center"]) + offsets
        if (sites < lo).any() or (sites > hi).any():
            raise SceneError(f"{key}.center", em["center"], f"the inlet face (its lattice "
                             f"of {len(sites)} points) must lie inside the domain {lo.tolist()} "
                             f".. {hi.tolist()}", source)
        sim = doc["simulation"]
        run = sim["duration"] if sim.get("steps") is None or sim["dt"] == "auto" \
            else sim["steps"] * sim["dt"]
        window = max(0.0, min(em.get("stop", math.inf), run) - em["start"])
        speed = em["speed"] if "speed" in em else em["rate"] / (len(offsets) * s * s)
        with np.errstate(over="ignore"):
            emitted = (speed * window / s + 2) * len(offsets)
        if not emitted <= MAX_EMITTED:
            name = "speed" if "speed" in em else "rate"
            raise SceneError(f"{key}.{name}", em[name], f"the emitter would add about "
                             f"{emitted:.3g} particles over the run; at most {MAX_EMITTED:,} "
                             "(a smaller rate, a shorter window or a larger fluid.spacing)",
                             source)
    for i, sink in enumerate(doc.get("sink", [])):
        if not all(sink["max"][a] > sink["min"][a] for a in range(3)):
            raise SceneError(f"sink[{i}].max", sink["max"], f"must exceed sink[{i}].min = "
                             f"{sink['min']} on every axis", source)


# --------------------------------------------------------------------------- the run

@dataclass(frozen=True)
class InletLayer:
    """An emitter in solver coordinates, with its face's lattice."""

    center: np.ndarray  # [3]
    direction: np.ndarray  # [3], unit
    u: np.ndarray
    w: np.ndarray
    offsets: np.ndarray  # [K, 3] the face's lattice
    half_extent: tuple[float, float] | None  # rectangle: (W/2, H/2); disc: None
    radius: float
    spacing: float  # the fluid spacing: layers this far apart, the face's lattice too
    speed: float
    start: float
    stop: float  # inf: until the end

    @property
    def per_layer(self) -> int:
        return len(self.offsets)

    @property
    def reach(self) -> float:
        """The radius of a ball about a layer's place that holds every particle which may
        block it (:meth:`Inflow._blocked`: within the margin along the direction, within the
        face plus the margin across it), with a relative allowance of 1e-6 for rounding: a
        device hands the rule the particles in that ball, and the rule decides as it would on
        all of them."""
        margin = BLOCKED_SPACINGS * self.spacing
        if self.half_extent is None:
            across = (self.radius + margin) ** 2
        else:
            across = (self.half_extent[0] + margin) ** 2 + (self.half_extent[1] + margin) ** 2
        return math.sqrt(margin * margin + across) * (1 + 1e-6)


def inlets(params) -> list[InletLayer]:
    """Every emitter of the scene, resolved (the speed from a rate included)."""
    out = []
    s = params.spacing
    for em in params.emitters:
        d, u, w = inlet_axes(em.direction)
        offsets = inlet_offsets(em.shape, s, em.radius, em.size, u, w)
        speed = em.speed if em.speed is not None else em.rate / (len(offsets) * s * s)
        out.append(InletLayer(center=np.asarray(em.center, dtype=np.float64), direction=d, u=u,
                              w=w, offsets=offsets,
                              half_extent=None if em.shape == "disc" else
                              (em.size[0] / 2, em.size[1] / 2),
                              radius=em.radius or 0.0, spacing=s, speed=float(speed),
                              start=em.start, stop=math.inf if em.stop is None else em.stop))
    return out


def emitted_capacity(params, initial: int) -> int:
    """The most particles a run holds: ``simulation.capacity`` if declared, else the initial
    fluid plus every layer the emitters emit over the run (sinks ignored), plus one layer each
    (the first of a window comes at once)."""
    if params.capacity is not None:
        return int(params.capacity)
    duration = params.n_frames * params.frame_dt
    total = initial
    for inlet in inlets(params):
        active = max(0.0, min(inlet.stop, duration) - inlet.start)
        total += (int(math.floor(inlet.speed * active / params.spacing)) + 2) * inlet.per_layer
    return total


def inside_sinks(x: np.ndarray, sinks) -> np.ndarray:
    """[N] bool: the rows of x ([N, 3], any precision) inside some sink box, bounds included
    (each coordinate compared in float64 with the box's float64 bounds)."""
    inside = np.zeros(len(x), dtype=bool)
    for lo, hi in sinks:
        inside |= np.all((x >= lo) & (x <= hi), axis=1)
    return inside


class Particles:
    """The particle state as :meth:`Inflow.exchange` sees it: a count, a sink's removal, the
    particles near a place, and new rows appended. Rows keep their order; removal keeps the
    survivors' order, and appended rows come after them."""

    #: the working precision of the state
    dtype: np.dtype

    @property
    def count(self) -> int:
        """Particles held now."""
        raise NotImplementedError

    def remove_inside(self, sinks) -> int:
        """Remove every particle inside a sink box (:func:`inside_sinks`); how many went."""
        raise NotImplementedError

    def near(self, point: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, v) on the host, [K, 3] in the working precision: at least every particle within
        ``reach`` of ``point`` (float64, solver coordinates), in any order."""
        raise NotImplementedError

    def append(self, x: np.ndarray, v: np.ndarray) -> None:
        """New particles ([K, 3] each, the working precision) after the present ones."""
        raise NotImplementedError


class HostParticles(Particles):
    """The state as host arrays: ``x``, ``v`` ([N, 3]) replaced by each change; ``changed``
    says whether there was one."""

    def __init__(self, x: np.ndarray, v: np.ndarray):
        self.x, self.v, self.dtype = x, v, x.dtype
        self.changed = False

    @property
    def count(self) -> int:
        return len(self.x)

    def remove_inside(self, sinks) -> int:
        inside = inside_sinks(self.x, sinks)
        removed = int(inside.sum())
        if removed:
            keep = ~inside
            self.x, self.v, self.changed = self.x[keep], self.v[keep], True
        return removed

    def near(self, point, reach):
        return self.x, self.v  # every particle: the rule picks the near ones itself

    def append(self, x, v):
        self.x = np.concatenate([self.x, x])
        self.v = np.concatenate([self.v, v])
        self.changed = True


class Inflow:
    """The emitters' phases and the sinks of one run; :meth:`exchange` after every step."""

    #: columns of :meth:`state`: per emitter
    STATE = ("phase", "emitted", "held_steps")

    def __init__(self, params, capacity: int):
        self.params = params
        self.capacity = int(capacity)
        self.inlets = inlets(params)
        self.sinks = [(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))
                      for lo, hi in params.sinks]
        self.phase = np.full(len(self.inlets), params.spacing, dtype=np.float64)
        self.emitted = np.zeros(len(self.inlets), dtype=np.int64)
        self.held_steps = np.zeros(len(self.inlets), dtype=np.int64)  # full or blocked
        self.removed = 0  # particles the sinks took (this process)
        self.messages: list[str] = []  # warnings not yet handed on (see take_messages)
        self._said: set[tuple[int, str]] = set()

    def state(self) -> np.ndarray:
        """[E, 3] float64: phase, emitted count, held steps per emitter (saved per frame)."""
        return np.stack([self.phase, self.emitted.astype(np.float64),
                         self.held_steps.astype(np.float64)], axis=1) \
            if len(self.inlets) else np.zeros((0, 3))

    def set_state(self, state: np.ndarray) -> None:
        """Continue from a saved :meth:`state` (a resume)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1, 3)
        if len(state) != len(self.inlets):
            raise InputError(f"the saved emitter state holds {len(state)} emitters, the "
                             f"scene has {len(self.inlets)}")
        self.phase = state[:, 0].copy()
        self.emitted = state[:, 1].astype(np.int64)
        self.held_steps = state[:, 2].astype(np.int64)

    def take_messages(self) -> list[str]:
        out, self.messages = self.messages, []
        return out

    def _say(self, i: int, kind: str, text: str) -> None:
        if (i, kind) not in self._said:  # once per emitter and cause
            self._said.add((i, kind))
            self.messages.append(text)

    def needs_state(self, t0: float, t1: float) -> bool:
        """Whether the step from t0 to t1 needs the particle state: a sink to apply, or a layer
        due (else :meth:`apply` only advances the phases, and takes empty arrays)."""
        if self.sinks:
            return True
        for i, inlet in enumerate(self.inlets):
            active = min(t1, inlet.stop) - max(t0, inlet.start)
            if active > 0 and self.phase[i] + inlet.speed * active >= self.params.spacing:
                return True
        return False

    def apply(self, x: np.ndarray, v: np.ndarray, t0: float, t1: float):
        """:meth:`exchange` on host arrays: ``x``, ``v`` [N, 3] solver coordinates in the
        working precision. Returns the new (x, v), or None when nothing changed."""
        particles = HostParticles(x, v)
        self.exchange(particles, t0, t1)
        return (particles.x, particles.v) if particles.changed else None

    def exchange(self, particles: Particles, t0: float, t1: float) -> None:
        """Remove what the sinks hold, emit what is due in the step from t0 to t1."""
        if self.sinks and particles.count:
            self.removed += particles.remove_inside(self.sinks)
        s, dtype = self.params.spacing, particles.dtype
        for i, inlet in enumerate(self.inlets):
            active = min(t1, inlet.stop) - max(t0, inlet.start)
            if active <= 0:
                continue
            self.phase[i] += inlet.speed * active
            new_x, new_v = [], []
            count = particles.count
            while self.phase[i] >= s:
                ahead = self.phase[i] - s
                if count + inlet.per_layer > self.capacity:
                    self._say(i, "full", f"emitter[{i}]: the particle capacity of "
                              f"{self.capacity:,} is reached at t = {t1:.4g} s; it emits "
                              "again once sinks make room (raise simulation.capacity for more)")
                    self._hold(i)
                    break
                place = inlet.center + ahead * inlet.direction
                if self._blocked(*particles.near(place, inlet.reach), inlet, ahead):
                    self._say(i, "blocked", f"emitter[{i}]: fluid blocks the inlet at t = "
                              f"{t1:.4g} s (a full tank); it waits until there is room")
                    self._hold(i)
                    break
                layer = inlet.center + inlet.offsets + ahead * inlet.direction
                new_x.append(layer.astype(dtype))
                new_v.append(np.broadcast_to((inlet.speed * inlet.direction).astype(dtype),
                                             layer.shape))
                count += inlet.per_layer
                self.emitted[i] += inlet.per_layer
                self.phase[i] -= s
            if new_x:
                particles.append(np.concatenate(new_x), np.concatenate(new_v))

    def _hold(self, i: int) -> None:
        self.phase[i] = self.params.spacing  # due again at the next step
        self.held_steps[i] += 1

    @staticmethod
    def _blocked(x: np.ndarray, v: np.ndarray, inlet: InletLayer, ahead: float) -> bool:
        """Whether fluid that does not move on with the inflow (slower than half its speed
        along the direction) lies within half a spacing of where the next layer goes.

        The jet's own layers, moving on, never block it: where they closed up (the
        tensile correction, E5, pulls neighbouring layers together) the density solve
        spaces them again."""
        if not len(x):
            return False
        # every value of a row from that row alone, each operation rounded once (no BLAS):
        # the answer for a subset holding every near particle is the answer for all of them
        margin = BLOCKED_SPACINGS * inlet.spacing
        rel = x.astype(np.float64) - (inlet.center + ahead * inlet.direction)
        vel = v.astype(np.float64)
        along = _dot(rel, inlet.direction)
        near = (np.abs(along) < margin) & (_dot(vel, inlet.direction)
                                           < SLOWER_THAN * inlet.speed)
        if not near.any():
            return False
        rel = rel[near]
        if inlet.half_extent is None:
            lateral = rel - along[near][:, None] * inlet.direction[None]
            return bool((_dot(lateral, lateral) < (inlet.radius + margin) ** 2).any())
        return bool(((np.abs(_dot(rel, inlet.u)) < inlet.half_extent[0] + margin)
                     & (np.abs(_dot(rel, inlet.w)) < inlet.half_extent[1] + margin)).any())


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a . b of [N, 3] rows with one vector [3] or with [N, 3] rows, as
    (a0 b0 + a1 b1) + a2 b2 in float64."""
    b = np.broadcast_to(b, a.shape)
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
